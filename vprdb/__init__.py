"""vprdb: a streaming map database for visual place recognition (HEAPUtil)."""

__version__ = "0.1.0"
