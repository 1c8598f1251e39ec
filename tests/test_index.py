"""The global index: exact search equals brute force; the compressed index finds the true nearest place."""

from __future__ import annotations

import numpy as np
import pytest

from vprdb.config import MapSettings
from vprdb.errors import VprdbError
from vprdb.store import GlobalIndex, MapStore
from vprdb.store.compressed_index import CompressedIndex


def brute_force(vectors: np.ndarray, queries: np.ndarray, c: int) -> tuple[np.ndarray, np.ndarray]:
    d = np.linalg.norm(queries[:, None, :].astype(np.float64) - vectors[None], axis=-1)
    order = np.argsort(d, axis=1, kind="stable")[:, :c]
    return order, np.take_along_axis(d, order, 1)


def routes(n: int, dim: int = 224, latent: int = 12, seed: int = 0) -> np.ndarray:
    """Places along smooth walks in a low-dimensional space, lifted with noise and L2-normalised."""
    rng = np.random.default_rng(seed)
    walk = (
        np.cumsum(0.3 * rng.standard_normal((n, latent)), 0)
        + np.repeat(rng.standard_normal((n // 100 + 1, latent)) * 3, 100, 0)[:n]
    )
    x = walk @ rng.standard_normal((latent, dim)) + 0.3 * rng.standard_normal((n, dim))
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def test_exact_search_returns_the_brute_force_neighbours_nearest_first():
    rng = np.random.default_rng(1)
    vectors = rng.standard_normal((500, 64)).astype(np.float32)
    queries = rng.standard_normal((7, 64)).astype(np.float32)
    ids = np.arange(1000, 1500)
    found, dists = GlobalIndex(ids, vectors).search(queries, 20)
    order, ref = brute_force(vectors, queries, 20)
    np.testing.assert_array_equal(found, ids[order])
    np.testing.assert_allclose(dists, ref, rtol=1e-4, atol=1e-4)


def test_asking_for_more_candidates_than_places_returns_every_place():
    index = GlobalIndex(np.array([5, 6, 7]), np.eye(3, dtype=np.float32))
    found, dists = index.search(np.array([0.0, 1.0, 0.0]), 20)
    assert found.shape == (1, 3) and found[0, 0] == 6 and dists[0, 0] == pytest.approx(0.0, abs=1e-6)


def test_distances_between_near_duplicates_are_exact_not_lost_to_cancellation():
    # unit vectors 1e-3 apart: ||q||^2 + ||x||^2 - 2 q.x cancels to a few float32 ulps of 2, so the
    # expanded form alone says 0 or 1e-3-ish noise; both indexes give the distance from the differences
    rng = np.random.default_rng(5)
    base = routes(400, dim=1024, seed=5)
    near = base[:8] + 1e-3 / np.sqrt(1024) * rng.choice([-1.0, 1.0], (8, 1024))
    near = (near / np.linalg.norm(near, axis=1, keepdims=True)).astype(np.float32)
    want = np.linalg.norm(near.astype(np.float64) - base[:8], axis=1)
    found, dists = GlobalIndex(np.arange(400), base).search(near, 3)
    np.testing.assert_array_equal(found[:, 0], np.arange(8))
    np.testing.assert_allclose(dists[:, 0], want, rtol=0.02)
    index = CompressedIndex(np.arange(400), base, {"dim": 1024, "coarse_dim": 16, "probe": 400})
    found, dists = index.search(base[:8], 3)
    np.testing.assert_array_equal(found[:, 0], np.arange(8))
    np.testing.assert_allclose(dists[:, 0], 0.0, atol=1e-6)


def test_compressed_search_finds_the_exact_nearest_neighbour_at_a_high_rate():
    n = 6000
    x = routes(n + 200)
    vectors, queries = x[:n], x[n:] + 0.02 * np.random.default_rng(2).standard_normal((200, x.shape[1]))
    exact, _ = GlobalIndex(np.arange(n), vectors).search(queries, 20)
    index = CompressedIndex(np.arange(n), vectors, {"dim": 32, "coarse_dim": 16, "probe": 12})
    found, dists = index.search(queries, 20)
    assert len(index) == n and index.dim == x.shape[1]
    assert np.mean(found[:, 0] == exact[:, 0]) >= 0.9
    assert np.mean([len(set(a) & set(b)) / 20 for a, b in zip(found, exact, strict=True)]) >= 0.8
    assert np.all(np.diff(dists, axis=1) >= 0)
    assert index.nbytes < vectors.nbytes / 4


def test_compressed_index_with_full_vectors_reranks_to_the_exact_distances():
    n = 3000
    x = routes(n + 50, seed=3)
    vectors, queries = x[:n], x[n:]
    index = CompressedIndex(np.arange(n), vectors, {"dim": 32, "probe": 8, "keep_full": True})
    found, dists = index.search(queries, 5)
    ref = np.linalg.norm(vectors[found] - queries[:, None], axis=-1)
    np.testing.assert_allclose(dists, ref, rtol=1e-4, atol=1e-4)


def test_a_compressed_index_filled_in_chunks_equals_one_built_at_once():
    n = 2000
    x = routes(n, seed=4)
    whole = CompressedIndex(np.arange(n), x, {"dim": 24, "probe": 6})
    streamed = CompressedIndex.fit(x, n, {"dim": 24, "probe": 6})
    for s in range(0, n, 700):
        streamed.add(np.arange(s, min(s + 700, n)), x[s : s + 700])
    a, _ = whole.search(x[:30], 10)
    b, _ = streamed.search(x[:30], 10)
    np.testing.assert_array_equal(a, b)


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def test_a_query_unlike_the_fitted_subspace_still_finds_the_places_near_it():
    # most of the map points anywhere; 300 places share a direction m, and queries of them taken in
    # another condition carry less of m. By the subspace part alone a query lies nearer any random
    # place than its own; each side's energy outside the subspace restores the true order
    rng = np.random.default_rng(8)
    noise = _unit(rng.standard_normal((6000, 448)))
    m, own = _unit(rng.standard_normal(448)), _unit(rng.standard_normal((300, 448)))
    vectors = np.concatenate([noise, _unit(0.8 * m + 0.6 * own)])
    queries = _unit(0.3 * m + 0.5 * own[:20] + 0.8 * _unit(rng.standard_normal((20, 448))))
    targets = len(noise) + np.arange(20)
    exact, _ = GlobalIndex(np.arange(len(vectors)), vectors).search(queries, 10)
    assert np.all(exact >= len(noise)) and np.all(exact[:, 0] == targets)
    conf = {"dim": 32, "coarse_dim": 16, "probe": 8}
    found, dists = CompressedIndex(np.arange(len(vectors)), vectors, conf).search(queries, 10)
    assert np.all(found >= len(noise))
    assert np.mean((found == targets[:, None]).any(1)) >= 0.9
    true = np.linalg.norm(vectors[found] - queries[:, None], axis=-1)
    np.testing.assert_allclose(dists, true, atol=0.3)  # near the true distances, not far below them
    blind = CompressedIndex(np.arange(len(vectors)), vectors, {**conf, "energy_outside": False})
    assert np.mean(blind.search(queries, 10)[0] >= len(noise)) < 0.1


def test_vectors_that_are_not_unit_length_are_ranked_by_the_subspace_alone():
    x = routes(500, dim=64, seed=9) * np.linspace(0.5, 2.0, 500, dtype=np.float32)[:, None]
    index = CompressedIndex(np.arange(500), x, {"dim": 8})
    assert index.model.conf["energy_outside"] is False
    assert CompressedIndex(np.arange(500), routes(500, dim=64, seed=9), {"dim": 8}).model.conf[
        "energy_outside"
    ]


@pytest.mark.parametrize(
    "make",
    [
        lambda x: GlobalIndex(np.arange(len(x)), x),
        lambda x: CompressedIndex(np.arange(len(x)), x, {"dim": 8}),
    ],
)
def test_a_query_of_the_wrong_dimension_is_a_clear_error(make):
    index = make(routes(300, dim=64))
    with pytest.raises(VprdbError, match="query dimension 32 does not match the index \\(64\\)"):
        index.search(np.zeros(32, np.float32), 5)


def test_vectors_that_do_not_match_their_ids_are_a_clear_error():
    with pytest.raises(VprdbError, match="vectors must be"):
        GlobalIndex(np.arange(3), np.zeros((4, 8), np.float32))


def test_a_map_above_the_threshold_gets_a_compressed_index_with_the_same_answers(tmp_path):
    from vprdb.store import PlaceRecord
    from vprdb.types import GlobalDescription, LocalFeatures

    k, d, n = 16, 8, 120
    x = routes(n, dim=k * d, seed=5)
    with MapStore.create(tmp_path / "m.vprdb", MapSettings(num_clusters=k)) as store:
        with store.writer() as w:
            t = w.ensure_traverse("t")
            none = np.zeros((0, 2), np.float32)
            w.add_places(
                [
                    PlaceRecord(
                        t,
                        i,
                        b"jpeg",
                        f"{i}.jpg",
                        f"{i:064d}",
                        float(i),
                        0.0,
                        None,
                        None,
                        None,
                        GlobalDescription(
                            x[i], x[i].reshape(k, d), np.ones(k, bool), np.zeros((3, 4), np.int16)
                        ),
                        LocalFeatures(none, np.zeros((0, 4), np.float32), np.zeros(0, np.float32)),
                        np.zeros(0, np.int16),
                        np.zeros(k),
                        0,
                    )
                    for i in range(n)
                ]
            )
        exact = store.global_index()
        compressed = store.global_index(exact_below=50, conf={"dim": 64, "probe": 11}, chunk=40)
    assert isinstance(exact, GlobalIndex) and isinstance(compressed, CompressedIndex)
    assert len(compressed) == n and compressed.dim == k * d
    a, _ = exact.search(x[:20], 5)
    b, _ = compressed.search(x[:20], 5)
    np.testing.assert_array_equal(a[:, 0], b[:, 0])
