"""Arrays <-> raw little-endian bytes, the form every array column takes."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


class BlobError(ValueError):
    """Stored bytes that do not make the array they should: the map's store reports its map damaged."""


def _shaped(flat: np.ndarray, shape: tuple[int, ...], nbytes: int, dtype: str) -> np.ndarray:
    try:
        return flat.reshape(shape)
    except ValueError:
        raise BlobError(f"a stored {dtype} array of {nbytes} bytes does not have the shape {shape}") from None


def to_blob(array: np.ndarray, dtype: str) -> bytes:
    """`dtype` without byte order ('f4', 'f2', 'i2', 'f8'); stored little-endian on every machine."""
    return np.ascontiguousarray(array, dtype=np.dtype(dtype).newbyteorder("<")).tobytes()


def from_blob(blob: bytes, dtype: str, shape: tuple[int, ...] = (-1,)) -> np.ndarray:
    """A writable native-order array (frombuffer alone would be read-only)."""
    try:
        flat = np.frombuffer(blob, dtype=np.dtype(dtype).newbyteorder("<")).astype(dtype)
    except (TypeError, ValueError):  # not bytes, or not a whole number of values
        raise BlobError(f"a stored {dtype} array is not a whole number of values ({_size(blob)})") from None
    return _shaped(flat, shape, len(blob), dtype)


def stack_blobs(blobs: Sequence[bytes], dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    """Many equal-sized blobs as one writable array of `shape` (rows first), with a single copy."""
    if len(blobs) == 0:
        return np.zeros(tuple(0 if s == -1 else s for s in shape), dtype)
    try:
        joined = bytearray().join(blobs)  # writable, so no second copy is needed on little-endian machines
        flat = np.frombuffer(joined, np.dtype(dtype).newbyteorder("<")).astype(dtype, copy=False)
    except (TypeError, ValueError):  # a NULL among them, or not a whole number of values
        raise BlobError(f"stored {dtype} arrays are missing or not whole numbers of values") from None
    return _shaped(flat, shape, len(joined), dtype)


def _size(blob: object) -> str:
    if isinstance(blob, bytes | bytearray | memoryview):
        return f"{len(blob)} bytes"
    return f"a {type(blob).__name__}"
