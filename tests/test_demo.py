"""The embedded demo teaches: on its street each stage of the method shows in the table."""

from __future__ import annotations

import pytest

from vprdb.demo import run_demo
from vprdb.errors import VprdbError


@pytest.mark.slow
def test_the_demo_table_shows_what_each_stage_adds(tmp_path):
    result = run_demo(tmp_path / "demo", frames=30, top_c=5)  # half the demo's street, C = 5: seconds
    assert result.report.queries == 30 and result.map_path.is_file()
    rows = {(r.mode, r.sequence): r for r in result.report.rows}
    r1 = {key: row.recall[1] for key, row in rows.items()}
    one = 1 / 30
    # look-alike buildings, paving seen everywhere and dusk confuse global retrieval; local matching sorts it
    assert r1[("global", False)] <= r1[("vanilla", False)] - 3 * one, r1
    # ES+PS keeps clearly fewer keypoints and answers as well as all of them, within one query
    assert rows[("es+ps", False)].storage < 0.85, rows[("es+ps", False)].storage
    assert r1[("es+ps", False)] >= r1[("vanilla", False)] - one, r1
    # the sequence filter answers at least as well as single frames
    assert r1[("vanilla", True)] >= r1[("vanilla", False)], r1


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"frames": 0}, "at least 1 frame"),
        ({"top_c": 0}, "top_c must be an integer"),
        ({"estimator": "magic"}, "unknown geometric estimator 'magic'"),
    ],
)
def test_bad_demo_options_are_refused_before_any_frame_is_drawn(tmp_path, kwargs, message):
    with pytest.raises(VprdbError, match=message):
        run_demo(tmp_path / "demo", **kwargs)
    assert not (tmp_path / "demo").exists()
