"""Maps that are damaged, half made, deleted or replaced while in use, or fed what they cannot hold.

Each case damages a real DuckDB map itself (cuts the file, flips its bytes, edits its records). What must
hold: one line, "MAP is damaged: ... (restore from a copy; `vprdb copy` what can be read)", from every
command that reads it; a map appears whole or not at all; a run that stores nothing leaves nothing behind.
"""

from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import duckdb
import numpy as np
import pytest
from conftest import run_cli
from datapaths import REPO
from framefiles import write
from mapcheck import SMALL, edit_duckdb, map_problems, recompute_gap, traverse_counts, write_traverses
from typer.testing import CliRunner

from vprdb.cli import app
from vprdb.config import map_settings
from vprdb.errors import VprdbError
from vprdb.sources import open_source
from vprdb.store import MapStore
from vprdb.store.engine import new_duckdb_file

pytestmark = pytest.mark.usefixtures("one_torch_thread")
HINT = "(restore from a copy; `vprdb copy` what can be read)"


def cli(*args: str):
    result = CliRunner().invoke(app, list(args), env={"COLUMNS": "400"})
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    lines = result.stderr.strip().splitlines()
    assert "Traceback" not in result.stderr
    return result.exit_code, lines


@pytest.fixture(scope="module")
def route(tmp_path_factory) -> str:
    return write_traverses(tmp_path_factory.mktemp("route"), ["day"], frames=4)["day"]


@pytest.fixture(scope="module")
def tiny_map(route, tmp_path_factory) -> Path:
    from vprdb.pipeline import Ingestor

    path = tmp_path_factory.mktemp("map") / "tiny.vprdb"
    with MapStore.create(path, SMALL) as store:
        Ingestor(store).run(open_source(route), "day")
    return path


def truncated(path: Path) -> None:
    with path.open("r+b") as f:
        f.truncate(path.stat().st_size // 2)


def flipped(path: Path) -> None:
    data = bytearray(path.read_bytes())
    rng = random.Random(5)
    for _ in range(64):  # past the file header, in the blocks the tables live in
        data[rng.randrange(4096, len(data))] ^= 0xFF
    path.write_bytes(bytes(data))


DAMAGE = {
    "cut to half its size": (truncated, "Could not read enough bytes"),
    "bytes flipped": (flipped, "checksum"),
    "settings row not JSON": (
        lambda p: edit_duckdb(p, "UPDATE map_meta SET settings = '{\"num_clusters\": 16, '"),
        "its settings record does not read",
    ),
    "settings row not an object": (
        lambda p: edit_duckdb(p, "UPDATE map_meta SET settings = '[1, 2]'"),
        "its settings record does not read",
    ),
    "a setting of the wrong type": (
        lambda p: edit_duckdb(p, "UPDATE map_meta SET settings = replace(settings, '2.0', '\"far\"')"),
        "positive_radius must be a finite number > 0 (got 'far')",
    ),
    "K changed": (
        lambda p: edit_duckdb(p, "UPDATE map_meta SET settings = replace(settings, ': 16', ': 32')"),
        "its settings say K=32 but its ES sums hold 16 clusters",
    ),
    "a table dropped": (lambda p: edit_duckdb(p, "DROP TABLE keypoints"), "keypoints does not exist"),
}


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_every_command_on_a_damaged_map_says_it_is_damaged_in_one_line(tiny_map, route, tmp_path, damage):
    how, reason = DAMAGE[damage]
    target = tmp_path / "city.vprdb"
    shutil.copy(tiny_map, target)
    how(target)
    before = target.read_bytes()
    frame = str(sorted(Path(route).glob("*.jpg"))[0])
    commands = {
        "info": ["info", str(target)],
        "query": ["query", str(target), frame],
        "ingest": ["ingest", str(target), route, "--traverse", "night", "--frame-positions"],
        "copy": ["copy", str(target), str(tmp_path / "copy.vprdb")],
        "index": ["index", str(target)],
    }
    if damage == "a table dropped":  # info, query and index never read the keypoints' table
        commands = {k: v for k, v in commands.items() if k in ("copy", "ingest")} | {
            "compact": ["compact", str(target), "--dry-run"]
        }
    for name, args in commands.items():
        code, lines = cli(*args)
        assert code == 1, (name, lines)
        assert len(lines) >= 1 and lines[-1].startswith(f"error: {target} is damaged: "), (name, lines)
        assert reason in lines[-1], (name, lines)
        assert sum(line.startswith("error:") for line in lines) == 1
        if name == "copy":
            copied = lines[-1]
        else:
            assert lines[-1].endswith(HINT), (name, lines)
    assert target.read_bytes() == before  # nothing wrote to it
    copy = tmp_path / "copy.vprdb"
    if copy.exists():  # what could be read of it, whole
        assert "that read whole into" in copied
        assert map_problems(str(copy)) == [] and recompute_gap(str(copy)) < 1e-9
    else:
        assert copied.endswith("(restore from a copy)"), copied


def test_copy_keeps_the_places_of_a_damaged_map_that_read_whole_and_recomputes_their_utility(
    tiny_map, route, tmp_path
):
    target = tmp_path / "city.vprdb"
    shutil.copy(tiny_map, target)
    edit_duckdb(
        target, "UPDATE keypoints SET count = count + 1 WHERE place_id = (SELECT min(id) FROM places)"
    )
    copy = tmp_path / "saved.vprdb"
    code, lines = cli("copy", str(target), str(copy))
    assert code == 1
    assert (
        lines[-1].startswith(f"error: {target} is damaged: ") and "keypoint rows do not add up" in lines[-1]
    )
    assert lines[-1].endswith(
        f"copied the 3 of its 4 places that read whole into {copy} (their utility recomputed), 1 left out"
    )
    assert traverse_counts(str(copy)) == {"day": 3}
    assert map_problems(str(copy)) == [] and recompute_gap(str(copy)) < 1e-9
    run_cli("ingest", str(copy), route, "--traverse", "day", "--frame-positions")  # the map goes on
    assert traverse_counts(str(copy)) == {"day": 4} and recompute_gap(str(copy)) < 1e-9


def test_an_array_of_the_wrong_size_in_a_place_says_the_map_is_damaged(tiny_map, route, tmp_path):
    target = tmp_path / "city.vprdb"
    shutil.copy(tiny_map, target)
    edit_duckdb(target, "UPDATE places SET vlad = 'abc'::BLOB WHERE id = (SELECT min(id) FROM places)")
    frame = str(sorted(Path(route).glob("*.jpg"))[0])
    for args in (["query", str(target), frame], ["utility", str(target), "--recompute", "--check"]):
        code, lines = cli(*args)
        assert code == 1 and lines[-1].startswith(f"error: {target} is damaged: stored f4 arrays"), lines


def test_a_file_without_tables_says_so_and_how_to_go_on(tmp_path):
    target = tmp_path / "half.vprdb"
    duckdb.connect(str(target)).close()  # what an older vprdb left when killed while creating a map
    code, lines = cli("info", str(target))
    assert code == 1 and "holds no tables: a creation that was cut short?); remove it" in lines[-1]


# ------------------------------------------------------------------------------------- whole or nothing


def test_a_killed_map_creation_leaves_no_map_or_a_whole_one_and_the_rerun_creates_it(tmp_path):
    rng = random.Random(3)
    outcomes = []
    for i in range(4):
        target = tmp_path / f"new{i}.vprdb"
        proc = subprocess.Popen(
            [sys.executable, "-m", "vprdb", "init", str(target)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            cwd=REPO,
        )
        time.sleep(rng.uniform(0.8, 2.5))  # python and the store load in about a second
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        if target.exists():
            outcomes.append("whole")
            assert map_problems(str(target)) == []
        else:
            outcomes.append("none")
            code, lines = cli("init", str(target))  # nothing in its way: the rerun creates it
            assert code == 0, lines
            assert map_problems(str(target)) == []
    print("killed creations:", outcomes)
    leftovers = [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]
    assert leftovers == []  # the next creation in the folder removed what a killed one left


def test_a_map_made_meanwhile_by_another_process_is_never_overwritten(tmp_path):
    target = tmp_path / "m.vprdb"
    made_meanwhile = "already exists \\(made meanwhile by another process\\)"
    with (
        pytest.raises(VprdbError, match=made_meanwhile),
        new_duckdb_file(str(target), target, "choose another path") as tmp,
    ):
        MapStore.create(tmp, SMALL).close()
        target.write_bytes(b"the other process's map")
    assert target.read_bytes() == b"the other process's map"
    assert [p.name for p in tmp_path.iterdir()] == ["m.vprdb"]


def test_a_copy_that_fails_midway_leaves_no_file(tiny_map, tmp_path):
    src = tmp_path / "src.vprdb"
    shutil.copy(tiny_map, src)
    edit_duckdb(src, "DROP TABLE keypoints")  # met after the other tables were copied
    code, lines = cli("copy", str(src), str(tmp_path / "dst.vprdb"))
    assert code == 1 and lines[-1].startswith(f"error: {src} is damaged: "), lines
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src.vprdb"]  # no hidden half copy either


# --------------------------------------------------------------------------------- while the run goes


def frames_then(route: str, action) -> object:
    """The route's frames; `action` runs after the second one, while the ingest is under way."""
    for i, frame in enumerate(open_source(route)):
        if i == 2:
            action()
        yield frame


def test_a_map_deleted_during_an_ingest_stops_it_and_no_empty_file_appears(route, tmp_path):
    from vprdb.pipeline import Ingestor

    target = tmp_path / "city.vprdb"
    MapStore.create(target, SMALL).close()
    store = MapStore.open(target)
    ingest = Ingestor(store, batch_size=1)

    def delete():
        target.unlink()
        target.with_name(target.name + ".wal").unlink(missing_ok=True)

    with pytest.raises(VprdbError, match="was deleted or replaced while in use; stopped without writing"):
        ingest.run(frames_then(route, delete), "day")
    store.close()
    assert not target.exists()


def test_a_map_replaced_during_an_ingest_stops_it_and_the_new_file_is_untouched(route, tiny_map, tmp_path):
    from vprdb.pipeline import Ingestor

    target = tmp_path / "city.vprdb"
    MapStore.create(target, SMALL).close()
    store = MapStore.open(target)
    ingest = Ingestor(store, batch_size=1)
    replacement = tmp_path / "other.vprdb"
    shutil.copy(tiny_map, replacement)
    before = replacement.read_bytes()
    with pytest.raises(VprdbError, match="was deleted or replaced while in use"):
        ingest.run(frames_then(route, lambda: os.replace(replacement, target)), "night")
    store.close()
    assert target.read_bytes() == before


@pytest.mark.parametrize("change", ["deleted", "replaced"])
def test_a_map_gone_while_a_query_reads_it_ends_the_frame_with_the_maps_error(
    route, tiny_map, tmp_path, change
):
    """The candidates are read in the localizer's read thread: the map's error still reaches the caller,
    and the localizer is free for the next frame and for closing."""
    from vprdb.config import QuerySettings
    from vprdb.images import decode_image, to_working
    from vprdb.pipeline import Localizer

    target = tmp_path / "city.vprdb"
    shutil.copy(tiny_map, target)
    frame = sorted(Path(route).glob("*.jpg"))[1]
    image = to_working(decode_image(frame.read_bytes(), frame.name))
    with MapStore.open(target, readonly=True) as store:
        localizer = Localizer(store, QuerySettings(cache_places=0))  # every frame reads its candidates
        try:
            assert localizer.localize(image).candidates
            if change == "deleted":
                target.unlink()
            else:
                other = tmp_path / "other.vprdb"
                shutil.copy(tiny_map, other)
                os.replace(other, target)
            for plausible in (None, lambda ids: np.ones(len(ids), bool)):  # a single frame, a sequence's
                with pytest.raises(VprdbError, match="was deleted or replaced while in use"):
                    localizer.localize(image, plausible=plausible)
        finally:
            localizer.close()


def test_lat_lon_positions_into_an_xy_map_are_refused_and_nothing_is_left(route, tmp_path):
    frames = sorted(Path(route).glob("*.jpg"))
    xy = tmp_path / "xy.csv"
    xy.write_text("path,x,y\n" + "".join(f"{f},{5 * i},0\n" for i, f in enumerate(frames[:2])))
    ll = tmp_path / "ll.csv"
    ll.write_text(
        "path,lat,lon\n" + "".join(f"{f},48.1,{11.5 + 1e-4 * i}\n" for i, f in enumerate(frames[2:]))
    )
    settings = map_settings(**{**SMALL.__dict__, "position_kind": "metres"})
    for first, second, kinds in ((xy, ll, ("lat/lon", "x,y")), (ll, xy, ("x,y", "lat/lon"))):
        target = tmp_path / f"{first.stem}.vprdb"
        MapStore.create(target, settings).close()
        run_cli("ingest", str(target), str(first), "--traverse", "a", "--allow-outside")
        proc = run_cli("ingest", str(target), str(second), "--traverse", "b", "--allow-outside", check=False)
        got, have = kinds
        assert proc.returncode == 1
        assert f"{got} positions, but the map {target} holds {have} positions" in proc.stderr.splitlines()[-1]
        assert traverse_counts(str(target)) == {"a": 2}  # no traverse b, empty or not
        assert map_problems(str(target)) == [] and recompute_gap(str(target)) < 1e-9


def test_a_run_that_skips_every_frame_exits_1_and_leaves_no_empty_traverse(tiny_map, route, tmp_path):
    target = tmp_path / "city.vprdb"
    shutil.copy(tiny_map, target)
    bad = tmp_path / "bad"
    write(bad / "empty.jpg", b"")
    write(bad / "text.jpg", b"hello\n" * 20)
    proc = run_cli("ingest", str(target), str(bad), "--traverse", "night", "--frame-positions", check=False)
    assert proc.returncode == 1
    assert (
        proc.stderr.splitlines()[-1]
        == f"error: {bad}: no frame could be ingested (2 skipped; see the reasons above)"
    )
    assert traverse_counts(str(target)) == {"day": 4}
    strict = run_cli(
        "ingest", str(target), str(bad), "--traverse", "night", "--frame-positions", "--strict", check=False
    )
    assert strict.returncode == 1 and "(stopped: --strict)" in strict.stderr
    assert traverse_counts(str(target)) == {"day": 4}
    query = run_cli("query", str(target), str(bad), check=False)
    assert query.returncode == 1 and len(query.stdout.splitlines()) == 2
    assert query.stderr.splitlines()[-1].startswith(f"error: {bad}: no frame could be localized (2 skipped")
    again = run_cli("ingest", str(target), route, "--traverse", "day", "--frame-positions")
    assert "ingested 0, skipped 0, duplicates 4" in again.stderr  # a re-run of known frames is no failure
