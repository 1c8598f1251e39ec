"""Structured synthetic VLAD descriptors, generated chunk by chunk (a 1M-place map never sits in memory).

Places lie on routes: each route is a smooth random walk in a low-dimensional latent space, lifted to
K x D by a fixed random basis plus per-place noise, then intra-normalised per cluster and L2-normalised
like a real VLAD vector. A query is a place seen again: its latent point jittered, with fresh noise.
"""

from __future__ import annotations

import numpy as np

default_conf = {
    "clusters": 16,
    "dim": 112,
    "latent": 48,
    "route": 500,
    "step": 0.25,
    "noise": 0.6,
    "query_jitter": 0.1,
    "seed": 0,
}


class SyntheticVlad:
    def __init__(self, conf: dict | None = None) -> None:
        self.conf = {**default_conf, **(conf or {})}
        c = self.conf
        rng = np.random.default_rng(c["seed"])
        self.basis = rng.standard_normal((c["latent"], c["clusters"] * c["dim"]), dtype=np.float32)
        self.basis /= np.sqrt(c["latent"])

    @property
    def dim(self) -> int:
        return self.conf["clusters"] * self.conf["dim"]

    def latent(self, start: int, stop: int) -> np.ndarray:
        """Latent points of places [start, stop): whole routes are generated, each from its own seed."""
        c = self.conf
        out = []
        for r in range(start // c["route"], (stop - 1) // c["route"] + 1):
            rng = np.random.default_rng((c["seed"], 1, r))
            walk = rng.standard_normal(c["latent"]) + np.cumsum(
                c["step"] * rng.standard_normal((c["route"], c["latent"])), 0
            )
            lo, hi = max(start - r * c["route"], 0), min(stop - r * c["route"], c["route"])
            out.append(walk[lo:hi])
        return np.concatenate(out).astype(np.float32)

    def lift(self, z: np.ndarray, seed: tuple) -> np.ndarray:
        c = self.conf
        rng = np.random.default_rng((c["seed"], *seed))
        x = z @ self.basis + c["noise"] * rng.standard_normal((len(z), self.dim), dtype=np.float32)
        x = x.reshape(len(z), c["clusters"], c["dim"])
        x /= np.linalg.norm(x, axis=-1, keepdims=True)
        x = x.reshape(len(z), -1)
        return x / np.linalg.norm(x, axis=1, keepdims=True)

    def places(self, start: int, stop: int) -> np.ndarray:
        """(stop - start, K*D) float32 map descriptors (deterministic for any chunking)."""
        return self.lift(self.latent(start, stop), (2, start, stop))

    def queries(self, place_index: np.ndarray) -> np.ndarray:
        """Queries that revisit the given places."""
        c = self.conf
        z = np.stack([self.latent(int(i), int(i) + 1)[0] for i in place_index])
        rng = np.random.default_rng((c["seed"], 3))
        z = z + c["query_jitter"] * rng.standard_normal(z.shape, dtype=np.float32)
        return self.lift(z, (4, len(z)))
