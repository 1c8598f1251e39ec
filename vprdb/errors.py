"""The one exception type the CLI shows to users as a single line."""


class VprdbError(Exception):
    """A user-facing error: the message names the file or setting and the reason."""


class MapBusyError(VprdbError):
    """The map is held by another writer (DuckDB allows one writer per file)."""


class BadFrameError(VprdbError):
    """One input frame cannot be used; the run may skip it and go on."""


class EngineMovedError(VprdbError):
    """Another writer moved the map to another utility engine since this writer read its state; the
    batch was rolled back and goes again under the engine the map follows now."""


class MapDamagedError(VprdbError):
    """A map whose file or records no longer read as a map (truncated, overwritten, edited by hand)."""

    def __init__(self, name: str, reason: str) -> None:
        super().__init__(f"{name} is damaged: {reason} (restore from a copy; `vprdb copy` what can be read)")
        self.name, self.reason = name, reason
