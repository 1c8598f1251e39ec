"""Deterministic synthetic street traverses: the embedded demo and the tests' data, with no external files.

One seed makes a straight street of distinct building fronts with identical distractors on the kerb;
`Street.render` shows frame i of a traverse in a `TraverseStyle` (camera offset, light), the same bytes
every time, and `write_demo` writes a reference and a query traverse with their ground truth.

Modules: `config` (street and traverse parameters, seeded draws), `textures` (facade drawing), `objects`
(kerb distractors, the case study's landmark), `planes` (rip-maps and per-pixel plane lookups), `street`
(the camera and rendering), `traverses` (traverse and demo folders on disk).
"""

from .config import QUERY, REFERENCE, StreetConfig, TraverseStyle
from .objects import insert_landmark, landmark_patch
from .street import Street
from .traverses import DemoPaths, frame_name, render_traverse, write_demo, write_traverse

__all__ = [
    "QUERY",
    "REFERENCE",
    "DemoPaths",
    "Street",
    "StreetConfig",
    "TraverseStyle",
    "frame_name",
    "insert_landmark",
    "landmark_patch",
    "render_traverse",
    "write_demo",
    "write_traverse",
]
