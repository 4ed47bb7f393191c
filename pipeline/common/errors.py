"""Exception types, one per kind of failure.

The CLI turns a :class:`SessionError` (or subclass) into the one line
``error: <where>: <what>`` and exit code 2; anything else is a bug (exit 1).
"""

from __future__ import annotations


class SessionError(Exception):
    """The session (or a file in it) is invalid, or a stage cannot succeed on it.

    Parameters
    ----------
    where : str
        The file or manifest field at fault, e.g. ``session.yaml: cameras.left.fx``
        or ``calibration/to_left/left.png``.
    what : str
        What is wrong, one line.
    """

    def __init__(self, where: str, what: str):
        super().__init__(f"{where}: {what}")
        self.where = where
        self.what = " ".join(str(what).split())

    def line(self) -> str:
        """The one-line message printed by the CLI."""
        return f"error: {self.where}: {self.what}"


class ManifestError(SessionError):
    """``session.yaml`` is missing, unreadable or violates the schema."""


class InputFileError(SessionError):
    """An input file (image, CSV) is missing, unreadable or inconsistent."""


class StageFailure(SessionError):
    """A stage cannot succeed on this session (e.g. too few usable poses)."""


class OutputError(SessionError):
    """The output folder cannot be used: not a folder, not writable, or inside the inputs."""


class ConfigError(SessionError):
    """``configs/pipeline.yaml`` or a parameter preset is invalid."""
