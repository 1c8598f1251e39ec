"""Arrays <-> raw little-endian bytes, the form every array column takes."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def to_blob(array: np.ndarray, dtype: str) -> bytes:
    """`dtype` without byte order ('f4', 'f2', 'i2', 'f8'); stored little-endian on every machine."""
    return np.ascontiguousarray(array, dtype=np.dtype(dtype).newbyteorder("<")).tobytes()


def from_blob(blob: bytes, dtype: str, shape: tuple[int, ...] = (-1,)) -> np.ndarray:
    """A writable native-order array (frombuffer alone would be read-only)."""
    return np.frombuffer(blob, dtype=np.dtype(dtype).newbyteorder("<")).astype(dtype).reshape(shape)


def stack_blobs(blobs: Sequence[bytes], dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    """Many equal-sized blobs as one writable array of `shape` (rows first), with a single copy."""
    if len(blobs) == 0:
        return np.zeros(tuple(0 if s == -1 else s for s in shape), dtype)
    joined = bytearray().join(blobs)  # writable, so no second copy is needed on little-endian machines
    return np.frombuffer(joined, np.dtype(dtype).newbyteorder("<")).astype(dtype, copy=False).reshape(shape)
