"""Deterministic synthetic street traverses: the embedded demo and the tests' data, with no external files.

One seed makes a straight street of building fronts with identical distractors on the kerb; options add
look-alike fronts (shared designs) and paving that repeats along the route. `Street.render` shows frame i
of a traverse in a `TraverseStyle` (camera offset, light, blur, passers-by), the same bytes every time,
and `write_demo` writes a reference and a query traverse with their ground truth. `demo_street` and
`DUSK` are the embedded demo's street and query: hard the way field data is hard.

Modules: `config` (street and traverse parameters, seeded draws), `textures` (facades and paving),
`objects` (kerb distractors, passers-by, the case study's landmark), `planes` (rip-maps and per-pixel
plane lookups), `street` (the camera and rendering), `traverses` (traverse and demo folders on disk).
"""

from .config import DUSK, QUERY, REFERENCE, StreetConfig, TraverseStyle, demo_street
from .objects import insert_landmark, landmark_patch
from .street import Street
from .traverses import DemoPaths, frame_name, render_traverse, write_demo, write_traverse

__all__ = [
    "DUSK",
    "QUERY",
    "REFERENCE",
    "DemoPaths",
    "Street",
    "StreetConfig",
    "TraverseStyle",
    "demo_street",
    "frame_name",
    "insert_landmark",
    "landmark_patch",
    "render_traverse",
    "write_demo",
    "write_traverse",
]
