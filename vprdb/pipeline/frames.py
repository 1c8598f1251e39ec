"""A source frame made ready for the map: decoded at working resolution, identified by its bytes."""

from __future__ import annotations

import numpy as np

from ..config import MapSettings
from ..errors import BadFrameError
from ..images import decode_image, sha256_bytes, to_working
from ..sources import Frame


def prepare_frame(frame: Frame, settings: MapSettings) -> tuple[np.ndarray, str]:
    """Decode one frame to working resolution and hash what identifies it (the file's bytes)."""
    if frame.error:
        raise BadFrameError(f"{frame.name}: {frame.error}")
    if frame.image is not None:
        native = frame.image
        digest = sha256_bytes(np.ascontiguousarray(native).tobytes())
    elif frame.data is not None:
        native = decode_image(frame.data, frame.name)
        digest = sha256_bytes(frame.data)
    else:
        raise BadFrameError(f"{frame.name}: no image data")
    return to_working(native, (settings.width, settings.height)), digest
