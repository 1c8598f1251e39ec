"""The sampled utility estimator: exact where the reservoir holds the map, bounded error, reproducible,
and a map that moves to it keeps every place and passes `vprdb utility --check`."""

from __future__ import annotations

import hashlib
import shutil

import duckdb
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_utility import random_map
from typer.testing import CliRunner

from vprdb.cli import app
from vprdb.config import map_settings
from vprdb.pipeline import Ingestor, load_state, switch_estimator
from vprdb.sources import open_source
from vprdb.store import MapStore
from vprdb.utility import batch_utility, es_bins, es_values, ps_values
from vprdb.utility.estimator import (
    FreshEstimates,
    Moments,
    Reservoir,
    SampledUtility,
    batch_sampled,
    content_rank,
    replay_sampled,
    reservoir_of,
    staleness_bound,
)
from vprdb.utility.selection import ps_ranking, select_clusters_rows


def cli(*args: str):
    """`vprdb ...` in this process (the models and the map's engine are what is tested, not start-up)."""
    result = CliRunner().invoke(app, list(args), env={"COLUMNS": "400"})
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    assert "Traceback" not in result.stderr
    return result


def route_map(rng, n, k=6, d=8, radius=1.0):
    """Places along a route whose slices drift smoothly (neighbours alike), official-style norms."""
    walk = np.cumsum(rng.normal(size=(n, k, d)) * 0.3, 0) + rng.normal(size=(1, k, d))
    noisy = walk + rng.normal(size=(n, k, d)) * 0.5
    slices = noisy / np.linalg.norm(noisy, axis=-1, keepdims=True) / np.sqrt(k)
    presence = rng.random((n, k)) > 0.1
    slices = slices * presence[..., None]
    positions = np.stack([np.arange(n) * radius * rng.uniform(0.5, 1.5), np.zeros(n)], 1)
    return slices, presence, positions


def ranks_of(n, seed=0):
    return np.array([content_rank(hashlib.sha256(str(i).encode()).hexdigest(), seed) for i in range(n)])


def test_a_map_the_reservoir_holds_gets_the_exact_ps_and_negative_counts():
    rng = np.random.default_rng(0)
    slices, presence, positions = random_map(rng, 3, 20, 4, 6, 1.0)
    n = len(slices)
    exact = batch_utility(slices, presence, positions, 1.0)
    est = batch_sampled(np.arange(n), ranks_of(n), slices, presence, positions, 1.0, size=n)
    np.testing.assert_array_equal(est.state.neg_count, exact.neg_count)
    np.testing.assert_allclose(est.state.ps_sum, exact.ps_sum, rtol=1e-9, atol=1e-12)
    assert est.moments.negative_pairs == exact.neg_count.sum()
    replay = replay_sampled(ranks_of(n), slices, presence, positions, 1.0, n, switched_at=0, refresh=2)
    # grown place by place, the last place was estimated against the whole map: exact too
    np.testing.assert_allclose(replay.state.ps_sum[-1], exact.ps_sum[-1], rtol=1e-9, atol=1e-12)


def test_the_estimate_does_not_depend_on_the_order_places_came_in():
    rng = np.random.default_rng(1)
    slices, presence, positions = route_map(rng, 300)
    ranks = ranks_of(300)
    est = batch_sampled(np.arange(300), ranks, slices, presence, positions, 1.0, size=40)
    order = rng.permutation(300)
    again = batch_sampled(order, ranks[order], slices[order], presence[order], positions[order], 1.0, size=40)
    np.testing.assert_allclose(again.state.ps_sum, est.state.ps_sum[order], rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(again.state.neg_count, est.state.neg_count[order])


@settings(max_examples=25, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(30, 160), size=st.integers(1, 40))
def test_the_estimate_lies_within_its_bound_of_the_exact_ps(seed, n, size):
    """PS = sqrt(u_bar) + mean over negatives of g(u), g(u) = -(sqrt(u) - sqrt(u_bar))^2 / (2 sqrt(u_bar));
    the estimate takes the mean of g over a sample instead, so it errs by at most max |g| over the
    negatives, whatever the sample."""
    rng = np.random.default_rng(seed)
    slices, presence, positions = route_map(rng, n, radius=float(rng.uniform(0.5, 3.0)))
    radius = 1.0
    est = ps_values(
        batch_sampled(np.arange(n), ranks_of(n, seed), slices, presence, positions, radius, size).state
    )
    exact_state = batch_utility(slices, presence, positions, radius)
    exact = ps_values(exact_state)
    for a in range(n):
        neg = np.linalg.norm(positions - positions[a], axis=1) > 2 * radius
        if not neg.any():
            continue
        d = np.linalg.norm(slices[neg] - slices[a][None], axis=-1)  # (m, K)
        root = np.sqrt((d**2).mean(0))  # sqrt(u_bar)
        with np.errstate(invalid="ignore", divide="ignore"):
            bound = np.where(root > 0, ((d - root) ** 2).max(0) / (2 * root), 0.0)
        present = presence[a]
        assert np.all(np.abs(est[a] - exact[a])[present] <= bound[present] + 1e-9)
        # and much tighter than the bound on average: the sample is the map's own negatives
    rel = np.nanmean(np.abs(est - exact)[presence]) / np.nanmean(exact[presence])
    assert rel < 0.05


@pytest.mark.parametrize("refresh", [1, 2, 3])
def test_no_estimate_is_staler_than_the_refresh_bound_and_the_bound_is_reached(refresh):
    """After every insert each place's estimate dates from a map of at least (R N + 1) / (R + 1) places
    (the estimator's module doc proves it); the FIFO schedule meets the bound exactly at some sizes."""
    head = 37
    engine = SampledUtility(4, 1.0, np.zeros((head, 2)), Moments.empty(4, 3), Reservoir(1))
    engine.refresh = refresh
    met = 0
    for n in range(head + 1, 3000):
        due = engine.append_foreign(np.zeros(2))
        assert len(due) == refresh  # never more rows than R
        oldest = int(engine.estimated_at.min())
        assert oldest >= staleness_bound(n, refresh) == -(-(refresh * n + 1) // (refresh + 1))
        met += oldest == staleness_bound(n, refresh)
    assert met > 0
    assert engine.estimated_at.max() == engine.n


def test_a_grown_map_replays_the_same_and_keeps_within_the_bound():
    rng = np.random.default_rng(4)
    slices, presence, positions = route_map(rng, 260)
    args = (ranks_of(260), slices, presence, positions, 1.0, 30, 50)
    one, two = replay_sampled(*args, 2), replay_sampled(*args, 2)
    np.testing.assert_array_equal(one.state.ps_sum, two.state.ps_sum)
    np.testing.assert_array_equal(one.state.es_sum, two.state.es_sum)
    np.testing.assert_array_equal(one.estimated_at, two.estimated_at)
    assert one.estimated_at.min() >= staleness_bound(260, 2) > 50  # the head was refreshed too
    for n in (60, 123, 200):  # and at every size on the way (a prefix of the map replays its past)
        part = replay_sampled(*(a[:n] if isinstance(a, np.ndarray) else a for a in args), 2)
        assert part.estimated_at.min() >= staleness_bound(n, 2)
    # refresh 0 is the estimator without it: each place's estimate as it came
    still = replay_sampled(*args, 0)
    assert list(still.estimated_at) == [50] * 50 + list(range(51, 261))


def test_estimating_when_read_gives_the_whole_map_estimate_and_reads_only_what_it_needs():
    """`FreshEstimates` over a grown map's sums gives each place the whole-map estimate; it reads a
    place's own slices and its near places', so a place without a position (every place near it, no
    negative: nan) costs no read of the map."""
    rng = np.random.default_rng(11)
    n, radius, size = 120, 1.0, 16
    slices, presence, positions = route_map(rng, n, radius=radius)
    positions[7] = np.nan
    ranks = ranks_of(n)
    grown = replay_sampled(ranks, slices, presence, positions, radius, size, 30, 2)
    whole = ps_values(batch_sampled(np.arange(n), ranks, slices, presence, positions, radius, size).state)
    asked = []

    def read(rows):
        asked.append(len(rows))
        return slices[rows]

    reservoir = reservoir_of(np.arange(n), ranks, positions, slices, size)
    fresh = FreshEstimates(read, positions, presence, grown.moments, reservoir, radius)
    got = fresh.ps(np.arange(n))
    np.testing.assert_allclose(got, whole, rtol=1e-9, atol=1e-12, equal_nan=True)
    assert np.isnan(got[7][presence[7]]).all()
    assert fresh.ps(np.array([7])).shape == (1, presence.shape[1]) and asked[-1] == 1


def _kept(ps, presence, high):
    return select_clusters_rows("es+ps", ps_ranking(ps, presence), presence, high)


def test_refreshing_brings_a_grown_map_closer_to_the_exact_engine():
    """A route that keeps going into new ground: the estimates made early drift from today's values;
    two refreshes an insert halve the PS error and keep more places' ES+PS sets as the exact engine's."""
    rng = np.random.default_rng(7)
    n = 400
    slices, presence, positions = route_map(rng, n)
    exact = batch_utility(slices, presence, positions, 1.0)
    ps_exact, high = ps_values(exact), es_bins(es_values(exact))
    kept_exact = _kept(ps_exact, presence, high)
    scores = {}
    for refresh in (0, 2):
        grown = replay_sampled(ranks_of(n), slices, presence, positions, 1.0, 40, n // 5, refresh)
        ps = ps_values(grown.state)
        es_high = es_bins(grown.state.es_sum / (n * (n - 1.0)))
        error = np.nanmean(np.abs(ps - ps_exact)[presence]) / np.nanmean(ps_exact[presence])
        same = (_kept(ps, presence, es_high) == kept_exact).all(1).mean()
        scores[refresh] = (error, same, bool((es_high == high).all()))
    assert scores[2][0] < 0.6 * scores[0][0]
    assert scores[2][1] > scores[0][1]
    assert scores[0][2] and scores[2][2]  # the ES pair sums need no refresh


@pytest.fixture(scope="module")
def switched_map(street, tmp_path_factory):
    """Every 2nd frame of the synthetic street (12 places, small images) ingested 4 places a batch into
    an exact map that moves to a 6-place reservoir estimator at 6 places: the batch that reaches 8 moves
    it, the last batch is estimated against a reservoir smaller than the map."""
    path = tmp_path_factory.mktemp("estimator") / "street.vprdb"
    settings = map_settings(
        position_kind="frames",
        max_keypoints=64,
        width=160,
        height=120,
        utility_switch_at=6,
        utility_samples=6,
    )
    events = []
    with MapStore.create(path, settings) as store:
        report = Ingestor(
            store, batch_size=4, events=lambda kind, payload: events.append((kind, payload))
        ).run(open_source(str(street.reference), every=2), "reference")
    return path, report, events


def test_a_map_that_moves_to_the_estimator_keeps_every_place_and_passes_the_check(switched_map, street):
    path, report, events = switched_map
    frames = len(list(open_source(str(street.reference), every=2)))
    assert report.ingested == frames == 12
    assert [p["places"] for kind, p in events if kind == "estimator"] == [8]  # after the batch that crossed 6
    with MapStore.open(path, readonly=True) as store:
        assert store.place_count() == frames
        assert store.utility_engine() == "sampled"
        history = store.utility_history()
        assert [(h["engine"], h["places"]) for h in history] == [("exact", 0), ("sampled", 8)]
        assert len(store.utility_view()) == frames
        # the 4 places after the move refreshed 2 each: all 8 estimated at the move, re-estimated since
        assert sorted(store.place_index().estimated_at) == [9] * 3 + [10] * 3 + [11] * 3 + [12] * 3
    result = cli("utility", str(path), "--check", "--json")
    assert result.exit_code == 0, result.stderr
    assert '"estimator": "sampled"' in result.stdout
    assert "replayed vs stored state" in result.stderr


def test_an_ingest_whose_map_another_writer_moves_meanwhile_goes_on_under_the_estimator(street, tmp_path):
    """Writers of one map reach its switch size together: the first moves it, and a batch of another
    that finds the map moved since it read its state goes again under the estimator."""
    path = tmp_path / "fleet.vprdb"
    settings = map_settings(
        position_kind="frames", max_keypoints=64, width=160, height=120, utility_samples=6
    )
    moved = []
    with MapStore.create(path, settings) as store:
        other = MapStore.open(path)

        def another_writer_moves_it(kind: str, payload: dict) -> None:
            if kind == "batch" and not moved:
                moved.append(switch_estimator(other, "sampled", "another writer reached the size"))

        report = Ingestor(store, batch_size=4, events=another_writer_moves_it).run(
            open_source(str(street.reference), every=2), "reference"
        )
        assert moved[0]["changed"] and report.ingested == store.place_count() == 12
        assert store.utility_engine() == "sampled"
        assert [h["engine"] for h in store.utility_history()] == ["exact", "sampled"]
    result = cli("utility", str(path), "--check")
    assert result.exit_code == 0, result.stderr


def test_the_check_refuses_a_sampled_map_whose_sums_were_changed(switched_map, tmp_path):
    path = tmp_path / "edited.vprdb"
    shutil.copy(switched_map[0], path)
    con = duckdb.connect(str(path))
    con.execute(
        "UPDATE place_clusters SET ps_sum = ps_sum * 1.01 WHERE place_id = (SELECT max(id) FROM places)"
    )
    con.close()
    assert cli("utility", str(path), "--check").exit_code == 1


def test_moving_back_to_exact_gives_the_batch_recompute_and_an_ingest_follows_the_engine(
    switched_map, tmp_path
):
    path = tmp_path / "back.vprdb"
    shutil.copy(switched_map[0], path)
    with MapStore.open(path) as store:
        moved = switch_estimator(store, "exact", "test")
        assert moved == {"changed": True, "engine": "exact", "from": "sampled", "places": store.place_count()}
        assert type(load_state(store)).__name__ == "MapUtilityState"
        assert store.moments() == (None, 0)
    assert cli("utility", str(path), "--check").exit_code == 0
    result = cli("utility", str(path), "--estimator", "sampled", "--check")  # moves, then checks
    assert result.exit_code == 0, result.stderr
    assert "moved exact -> sampled" in result.stderr


def test_init_explains_when_a_map_moves_to_the_estimator_and_stores_it(tmp_path):
    help_text = " ".join(cli("init", "--help").stdout.split())
    assert (
        "A map moves to the estimator when it reaches --utility-switch-at places (default 10000" in help_text
    )
    assert "0.984" in help_text and "0.728 with R=2" in help_text
    assert "--utility-refresh" in help_text
    plain = tmp_path / "plain.vprdb"
    assert cli("init", str(plain)).exit_code == 0
    with MapStore.open(plain, readonly=True) as store:  # starts exact, moves at 10k places
        assert store.settings.utility_switch_at == 10_000
        assert store.utility_engine() == "exact"
    never = tmp_path / "never.vprdb"
    assert cli("init", str(never), "--utility-switch-at", "0").exit_code == 0
    with MapStore.open(never, readonly=True) as store:
        assert store.settings.utility_switch_at is None
    path = tmp_path / "big.vprdb"
    result = cli(
        "init",
        str(path),
        "--utility-estimator",
        "sampled",
        "--utility-samples",
        "256",
        "--utility-refresh",
        "3",
    )
    assert result.exit_code == 0, result.stderr
    with MapStore.open(path, readonly=True) as store:
        assert store.settings.utility_estimator == "sampled"
        assert store.settings.utility_samples == 256
        assert store.settings.utility_refresh == 3
        assert store.utility_engine() == "sampled"
    moving = tmp_path / "moving.vprdb"
    assert cli("init", str(moving), "--utility-switch-at", "5000").exit_code == 0
    with MapStore.open(moving, readonly=True) as store:
        assert store.settings.utility_switch_at == 5000
        assert store.utility_engine() == "exact"
    result = cli("init", str(tmp_path / "bad.vprdb"), "--utility-estimator", "guess")
    assert result.exit_code == 1 and "utility_estimator must be one of exact, sampled" in result.stderr
    result = cli("init", str(tmp_path / "bad.vprdb"), "--utility-refresh", "-1")
    assert result.exit_code == 1 and "utility_refresh must be an integer in 0..64 (got -1)" in result.stderr
