"""A compressed global index for large maps: PCA-reduced vectors in an inverted file (IVF).

Why: at 1M places the full 1792-d float32 matrix is 7.2 GB, and even an exact scan of PCA-128 float32
(512 MB) costs ~80-100 ms on these 2 cores: one query is bound by memory bandwidth, so the index must
read less per query, not only hold less. Here every vector is projected on the map's top `dim`
principal components and stored float16 (1M x 256 = 512 MB), grouped by its coarse k-means list
(fitted on the first `coarse_dim` components, the ones with the most variance). A query scans only the
`probe` lists nearest to it (~3-5% of the map at 1M), exactly in float32 on the reduced vectors, and
re-ranks the best `rerank` with the full vectors when they are kept (small maps only).

Distances: the squared distance is the part inside the subspace plus the part outside it,
||P(q - x)||^2 + ||r_q - r_x||^2. The second is not stored, but for unit vectors (every VLAD) each
place's own ||r_x||^2 = 1 - ||x_hat||^2 follows from its code, and the query's from the query itself;
the cross term of two unrelated residuals vanishes in high dimension, so the index ranks by
||P(q - x)||^2 + ||r_q||^2 + ||r_x||^2. The subspace part alone (`energy_outside: False`) ranks places that
the subspace represents badly as near whatever the query is: on a map whose sample was mostly unlike
the query (100k random-direction VLADs beside 200 real places), it left the real places out of a
night query's 40 nearest, which this estimate finds (docs/map-size.md).

Build it in one go (`CompressedIndex(place_ids, vectors)`) or stream a map that does not fit in memory:
`CompressedIndex.fit(sample)`, then `add(ids, vectors)` chunk by chunk.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ..clustering import fit_kmeans, nearest
from ..errors import VprdbError

default_conf = {
    "dim": 128,  # PCA components kept (capped at the sample's rank)
    "dtype": "float32",  # storage of the reduced vectors (float16 halves it, but converting costs ~5x)
    "pca_samples": 20_000,  # vectors the projection is fitted on
    "coarse_dim": 64,  # leading components the coarse quantizer works on
    "lists": None,  # coarse lists; None: ~sqrt(N) of the fitting sample's map size hint
    "probe": 48,  # lists scanned per query
    "rerank": 100,  # short list re-ranked with the full vectors, when kept
    "keep_full": False,  # keep the full vectors for the re-rank (memory: N x D float32)
    "train_size": 50_000,  # vectors the coarse k-means is trained on
    "iterations": 12,  # coarse k-means rounds at most (fewer when no vector changes list)
    "energy_outside": True,  # add the energy outside the subspace (off unless the fitted vectors are unit)
    "seed": 0,
}
# Energies outside the subspace below this are float32 rounding of the codes, taken as none.
_ENERGY_RESOLUTION = 1e-5


def fit_pca(sample: np.ndarray, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """(mean (D,), components (d, D)) of the top d <= rank principal directions.

    The eigendecomposition runs on the smaller of the covariance and the Gram matrix, and asks LAPACK
    for the top d pairs only (a full 1792 x 1792 `eigh` costs seconds on these cores).
    """
    x = np.asarray(sample, np.float32)
    mean = x.mean(0)
    centred = x - mean  # float32 products (the big ones), float64 eigendecomposition
    gram = centred.shape[0] < centred.shape[1]
    m = ((centred @ centred.T) if gram else (centred.T @ centred)).astype(np.float64)
    d = min(dim, m.shape[0] - 1 if gram else m.shape[0])
    w, v = scipy.linalg.eigh(m, subset_by_index=[m.shape[0] - d, m.shape[0] - 1], driver="evr")
    w, v = w[::-1], v[:, ::-1]
    keep = w > max(w[0], 0.0) * 1e-10  # drop directions the sample does not span
    w, v = w[keep], v[:, keep]
    comps = (v.T @ centred.astype(np.float64)) / np.sqrt(w)[:, None] if gram else v.T
    return mean, np.ascontiguousarray(comps, np.float32)


@dataclass(frozen=True)
class IndexModel:
    """What a compressed index was fitted to, without its vectors: settings, projection, coarse lists.

    A map stores it once and each place's code (`CompressedIndex.encode`), so a query rebuilds the
    index by reading codes (`from_model` + `add_encoded`) instead of fitting and projecting.
    """

    conf: dict
    mean: np.ndarray  # (D,) float32
    components: np.ndarray  # (d, D) float32
    centroids: np.ndarray  # (lists, coarse d) float32


class CompressedIndex:
    def __init__(self, place_ids: np.ndarray, vectors: np.ndarray, conf: dict | None = None) -> None:
        """Fit on the map's own vectors and index all of them (the map fits in memory)."""
        vectors = _matrix(vectors, len(place_ids))
        self._setup(vectors, len(vectors), conf)
        self.add(place_ids, vectors)

    @classmethod
    def fit(cls, sample: np.ndarray, size_hint: int, conf: dict | None = None) -> CompressedIndex:
        """An empty index whose projection and coarse lists are fitted on `sample` of a map of about
        `size_hint` places; fill it with `add`."""
        index = cls.__new__(cls)
        index._setup(_matrix(sample, len(sample)), size_hint, conf)
        return index

    @classmethod
    def from_model(cls, model: IndexModel) -> CompressedIndex:
        """An empty index of a stored model; fill it with `add_encoded` (or `add`)."""
        index = cls.__new__(cls)
        index._start(model.conf, model.mean, model.components, model.centroids)
        return index

    def _setup(self, sample: np.ndarray, size_hint: int, conf: dict | None) -> None:
        conf = {**default_conf, **(conf or {})}
        if len(sample) < 2:
            raise VprdbError("a compressed index needs at least 2 vectors to fit on")
        norms = np.linalg.norm(sample, axis=1)
        conf["energy_outside"] = bool(conf["energy_outside"]) and bool(np.all(np.abs(norms - 1.0) < 1e-3))
        mean, components = fit_pca(sample[: conf["pca_samples"]], int(conf["dim"]))
        reduced = (sample[: conf["train_size"]] - mean) @ components.T
        lists = conf["lists"] or int(round(np.sqrt(max(size_hint, 1))))
        lists = int(np.clip(lists, 1, len(reduced)))
        coarse_dim = min(int(conf["coarse_dim"]), reduced.shape[1])
        centroids = fit_kmeans(
            reduced[:, :coarse_dim],
            lists,
            seed=int(conf["seed"]),
            max_cells=None,  # train_size already caps the sample
            iterations=int(conf["iterations"]),
        )
        self._start(conf, mean, components, centroids)

    def _start(self, conf: dict, mean: np.ndarray, components: np.ndarray, centroids: np.ndarray) -> None:
        self.conf = {**default_conf, **conf}
        self.mean = np.asarray(mean, np.float32)
        self.components = np.asarray(components, np.float32)
        self.centroids = np.asarray(centroids, np.float32)
        self._input_dim = int(self.mean.shape[0])
        self._coarse_dim = int(self.centroids.shape[1])
        self._adds_outside = bool(self.conf["energy_outside"])
        mean64 = self.mean.astype(np.float64)
        self._mean_coords = self.components.astype(np.float64) @ mean64  # (d,) the mean's code part
        self._mean_sq = float(mean64 @ mean64)
        empty = np.zeros(0, np.int64)
        full = np.zeros((0, self._input_dim), np.float32) if self.conf["keep_full"] else None
        self._chunks: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]] = [
            (empty, np.zeros((0, self.components.shape[0]), self.conf["dtype"]), empty, full)
        ]
        self._built = False

    @property
    def model(self) -> IndexModel:
        return IndexModel(dict(self.conf), self.mean, self.components, self.centroids)

    def _project(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x, np.float32) - self.mean) @ self.components.T

    def _place_energy_outside(
        self, reduced: np.ndarray, sq_norms: np.ndarray, chunk: int = 65536
    ) -> np.ndarray:
        """(N,) float32 ||r_x||^2 of unit vectors from their codes: 1 - ||mean + z C||^2; zeros when
        the index does not add it."""
        out = np.zeros(len(reduced), np.float32)
        if not self._adds_outside:
            return out
        for s in range(0, len(reduced), chunk):
            z = reduced[s : s + chunk].astype(np.float64)
            inside = self._mean_sq + 2.0 * (z @ self._mean_coords) + sq_norms[s : s + chunk]
            out[s : s + chunk] = _resolved(1.0 - inside)
        return out

    def _query_energy_outside(self, q: np.ndarray, reduced: np.ndarray) -> np.ndarray:
        """(B,) ||r_q||^2 of the queries, from the full vectors; zeros when the index does not add it."""
        if not self._adds_outside:
            return np.zeros(len(q))
        outside = ((q - self.mean) - reduced @ self.components).astype(np.float64)
        return _resolved(np.einsum("ij,ij->i", outside, outside))

    def encode(self, vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lists (N,) int64, reduced (N, d) float32) of vectors: what `add_encoded` files."""
        x = _matrix(vectors, len(vectors))
        if x.shape[1] != self._input_dim:
            raise VprdbError(f"vectors have dimension {x.shape[1]}, the index {self._input_dim}")
        reduced = self._project(x)
        return nearest(reduced[:, : self._coarse_dim], self.centroids), reduced

    def add(self, place_ids: np.ndarray, vectors: np.ndarray) -> None:
        """Project and file a chunk of vectors (the full ones are dropped unless `keep_full`)."""
        ids = np.asarray(place_ids, np.int64)
        x = _matrix(vectors, len(ids))
        lists, reduced = self.encode(x)
        full = np.array(x, np.float32) if self.conf["keep_full"] else None
        self._chunks.append((ids, reduced.astype(self.conf["dtype"]), lists, full))
        self._built = False

    def add_encoded(self, place_ids: np.ndarray, lists: np.ndarray, reduced: np.ndarray) -> None:
        """File a chunk `encode` gave (an index that keeps the full vectors needs `add`)."""
        if self.conf["keep_full"]:
            raise VprdbError("an index that keeps the full vectors is filled with add()")
        ids = np.asarray(place_ids, np.int64)
        reduced = _matrix(reduced, len(ids))
        if reduced.shape[1] != self.components.shape[0]:
            raise VprdbError(f"codes have dimension {reduced.shape[1]}, the index {self.components.shape[0]}")
        self._chunks.append((ids, reduced.astype(self.conf["dtype"]), np.asarray(lists, np.int64), None))
        self._built = False

    def _build(self) -> None:
        """Join the chunks, ordered by list so that each list is one contiguous block."""
        ids, reduced, lists, full = (list(parts) for parts in zip(*self._chunks, strict=True))
        self._chunks = []
        lists = np.concatenate(lists)
        order = np.argsort(lists, kind="stable")
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        lists = lists[order]
        self.place_ids = np.concatenate(ids)[order]
        self.reduced = _placed(reduced, rank)
        self.full = _placed(full, rank) if self.conf["keep_full"] else None
        self._chunks = [(self.place_ids, self.reduced, lists, self.full)]
        sq_norms = _row_sq_norms(self.reduced)
        self._outside = self._place_energy_outside(self.reduced, sq_norms)
        self._scan_sq = sq_norms + self._outside  # what a scan adds to -2 x.q, folded in once
        self._offsets = np.searchsorted(lists, np.arange(len(self.centroids) + 1))
        # lists are chosen by the same estimate (their members' mean energy outside); empty ones last
        sizes = np.diff(self._offsets)
        mean_outside = np.bincount(lists, self._outside, len(sizes)) / np.maximum(sizes, 1)
        self._list_outside = np.where(sizes > 0, mean_outside, np.inf)
        self._built = True

    def __len__(self) -> int:
        return int(sum(len(c[0]) for c in self._chunks))

    @property
    def dim(self) -> int:
        """The dimension of the vectors it indexes (and of the queries it takes)."""
        return self._input_dim

    @property
    def list_sizes(self) -> np.ndarray:
        """Places per coarse list (a lopsided split makes some queries scan far more)."""
        if not self._built:
            self._build()
        return np.diff(self._offsets)

    @property
    def nbytes(self) -> int:
        """Memory of what a search reads: reduced vectors, norms, ids, projection, lists, full vectors."""
        if not self._built:
            self._build()
        parts = (
            self.reduced,
            self._scan_sq,
            self._outside,
            self.place_ids,
            self.mean,
            self.components,
            self.centroids,
            self._offsets,
        )
        return int(sum(a.nbytes for a in parts) + (self.full.nbytes if self.full is not None else 0))

    def search(self, queries: np.ndarray, top_c: int) -> tuple[np.ndarray, np.ndarray]:
        """(place_ids (B, C), distances (B, C)), nearest first; C = min(top_c, N)."""
        if not self._built:
            self._build()
        q = np.asarray(queries, np.float32)
        q = q.reshape(1, -1) if q.ndim == 1 else q
        if q.ndim != 2 or q.shape[1] != self.dim:
            raise VprdbError(f"query dimension {q.shape[-1]} does not match the index ({self.dim})")
        c = min(int(top_c), len(self))
        ids = np.zeros((len(q), max(c, 0)), np.int64)
        dists = np.zeros((len(q), max(c, 0)), np.float32)
        if c <= 0:
            return ids, dists
        reduced = self._project(q)
        q_outside = self._query_energy_outside(q, reduced)
        probe = min(int(self.conf["probe"]), len(self.centroids))
        coarse = nearest_lists(reduced[:, : self._coarse_dim], self.centroids, probe, self._list_outside)
        for b in range(len(q)):
            rows, sq = self._scan(coarse[b], reduced[b], c)
            if self.full is not None:
                short = _smallest(sq, min(int(self.conf["rerank"]), len(rows)))
                rows = rows[short]
                diff = self.full[rows] - q[b]
                sq = np.einsum("ij,ij->i", diff, diff)
            best = _smallest(sq, c)
            if self.full is None:  # the scan's expanded form loses ~1e-5 to cancellation (index.py)
                diff = self.reduced[rows[best]].astype(np.float32) - reduced[b]
                best_sq = np.einsum("ij,ij->i", diff, diff) + self._outside[rows[best]] + q_outside[b]
            else:
                best_sq = sq[best]
            order = np.argsort(best_sq, kind="stable")
            ids[b] = self.place_ids[rows[best[order]]]
            dists[b] = np.sqrt(np.maximum(best_sq[order], 0.0))
        return ids, dists

    def _scan(self, lists: np.ndarray, q: np.ndarray, c: int) -> tuple[np.ndarray, np.ndarray]:
        """Rows of the probed lists and their squared distances to q by the index's estimate, less the
        query's own energy outside the subspace (the same for every row, so it orders them alike); every
        row when the lists hold fewer than c. Each list is a contiguous block, scanned in place."""
        spans = [(int(self._offsets[j]), int(self._offsets[j + 1])) for j in lists]
        if sum(hi - lo for lo, hi in spans) < c:
            spans = [(0, len(self.place_ids))]
        q_sq = float(q @ q)
        rows = np.concatenate([np.arange(lo, hi) for lo, hi in spans])
        sq = (
            np.concatenate(
                [
                    self._scan_sq[lo:hi] - 2.0 * (self.reduced[lo:hi].astype(np.float32, copy=False) @ q)
                    for lo, hi in spans
                ]
            )
            + q_sq
        )
        return rows, sq


def nearest_lists(
    x: np.ndarray, centroids: np.ndarray, probe: int, offsets: np.ndarray | None = None
) -> np.ndarray:
    """(B, probe) nearest coarse lists of each row, nearest first; `offsets` (lists,) is added to each
    list's squared distance."""
    d = np.einsum("ij,ij->i", centroids, centroids)[None, :] - 2.0 * (x @ centroids.T)
    if offsets is not None:
        d = d + offsets[None, :]
    part = _smallest_rows(d, probe)
    order = np.argsort(np.take_along_axis(d, part, 1), axis=1, kind="stable")
    return np.take_along_axis(part, order, 1)


def _smallest(values: np.ndarray, k: int) -> np.ndarray:
    if k >= len(values):
        return np.arange(len(values))
    return np.argpartition(values, k - 1)[:k]


def _smallest_rows(values: np.ndarray, k: int) -> np.ndarray:
    if k >= values.shape[1]:
        return np.broadcast_to(np.arange(values.shape[1]), values.shape).copy()
    return np.argpartition(values, k - 1, axis=1)[:, :k]


def _placed(parts: list[np.ndarray], rank: np.ndarray) -> np.ndarray:
    """The parts' rows joined, row i at rank[i], each part let go once placed: joining, then ordering,
    held the reduced vectors three times over (a query of a 1M-place map peaked at 2289 MB with that,
    2190-2214 MB with this)."""
    out = np.empty((len(rank), *parts[0].shape[1:]), parts[0].dtype)
    start = 0
    while parts:
        part = parts.pop(0)
        out[rank[start : start + len(part)]] = part
        start += len(part)
    return out


def _matrix(vectors: np.ndarray, n: int) -> np.ndarray:
    x = np.asarray(vectors, np.float32)
    if x.ndim != 2 or x.shape[0] != n:
        raise VprdbError(f"vectors must be (N, dim) for N={n}, got {x.shape}")
    return x


def _resolved(energy: np.ndarray) -> np.ndarray:
    return np.where(energy < _ENERGY_RESOLUTION, 0.0, energy)


def _row_sq_norms(x: np.ndarray, chunk: int = 65536) -> np.ndarray:
    out = np.empty(len(x), np.float32)
    for s in range(0, len(x), chunk):
        block = x[s : s + chunk].astype(np.float32)
        out[s : s + chunk] = np.einsum("ij,ij->i", block, block)
    return out
