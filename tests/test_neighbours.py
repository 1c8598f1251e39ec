"""The neighbour grid answers exactly what a scan of every position with `negative_mask` answers."""

from __future__ import annotations

import numpy as np
import pytest

from vprdb.utility import negative_mask
from vprdb.utility.neighbours import NearIndex


def scanned(positions: np.ndarray, point: np.ndarray, radius: float) -> np.ndarray:
    with np.errstate(over="ignore", invalid="ignore"):  # the non-finite positions of one test
        return np.flatnonzero(~negative_mask(np.asarray(point).reshape(1, 2), positions, radius)[0])


@pytest.mark.parametrize("radius", [2.0, 0.37, 25.0])
def test_grown_index_matches_a_scan(radius: float) -> None:
    rng = np.random.default_rng(1)
    # a route walked twice (places dense along a line), scattered places, and points exactly 2P apart
    # and on cell boundaries, where rounding decides
    route = np.stack([np.arange(3000) * 0.5, np.zeros(3000)], 1)
    scatter = rng.uniform(-200, 200, (1500, 2))
    cell = 2 * radius * (1 + 1e-6)
    edges = np.array([[2 * radius, 0.0], [0.0, 2 * radius], [cell, cell], [-cell, 0.0], [4 * radius, 0]])
    positions = np.concatenate([route, scatter, edges, route + [0.0, 1.9 * radius]])
    order = rng.permutation(len(positions))
    index = NearIndex(radius, positions[order[:700]])
    for i in order[700:]:  # several re-sorts along the way
        index.add(positions[i])
    grown = positions[order]
    np.testing.assert_array_equal(index.positions, grown)
    probes = np.concatenate(
        [grown[rng.choice(len(grown), 300)], rng.uniform(-250, 1600, (200, 2)), edges, [[0, 0]]]
    )
    for p in probes:
        np.testing.assert_array_equal(index.near(p), scanned(grown, p, radius))


def test_positions_without_a_cell_are_always_candidates() -> None:
    positions = np.array([[0.0, 0.0], [np.nan, 0.0], [1.0, np.inf], [1e300, 0.0], [3.0, 0.0], [-1e300, 5.0]])
    index = NearIndex(2.0, positions[:2])
    for p in positions[2:]:
        index.add(p)
    for p in [*positions, [np.nan, np.nan], [2.0, 0.0], [1e300, 1.0], [np.inf, np.inf]]:
        with np.errstate(over="ignore", invalid="ignore"):
            near = index.near(p)
        np.testing.assert_array_equal(near, scanned(positions, p, 2.0))


@pytest.mark.parametrize("radius", [0.0, -1.0])
def test_no_positive_radius_scans(radius: float) -> None:
    positions = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]])
    index = NearIndex(radius, positions)
    for p in positions:
        np.testing.assert_array_equal(index.near(p), scanned(positions, p, radius))


def test_empty_index() -> None:
    index = NearIndex(2.0, np.zeros((0, 2)))
    assert index.near(np.array([1.0, 1.0])).tolist() == []
    index.add(np.array([1.0, 2.0]))
    assert index.near(np.array([1.0, 1.0])).tolist() == [0]
