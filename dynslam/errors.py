"""The one exception family of dynslam.

Library code raises these; only the CLI prints them (one line, exit status 1).
Messages say what was expected and where (file, line, config key).
"""

from __future__ import annotations


class DynSlamError(Exception):
    """Base class of every error dynslam raises on purpose."""


class InputError(DynSlamError):
    """A file or folder given to dynslam is missing, malformed or inconsistent."""

    def __init__(self, path, message: str, line: int | None = None):
        self.path = str(path)
        self.line = line
        self.reason = message
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")

    def __reduce__(self):
        # Rebuild from the original arguments (the default would pass the formatted message
        # alone), so the error survives pickling and copying between worker processes.
        return (type(self), (self.path, self.reason, self.line))


class BadFrameError(InputError):
    """One frame of an otherwise usable sequence cannot be used.

    The pipeline may skip such a frame (with a warning) or stop, as the config says.
    kind: 'missing' (listed file not there), 'corrupt' (undecodable or truncated image),
    'size' (colour and depth, or image and camera, differ in size), 'format' (wrong pixel
    type, e.g. 8-bit or float depth), 'empty_depth' (no valid depth reading at all).
    index: the frame's index in the sequence, when known.
    """

    KINDS = ("missing", "corrupt", "size", "format", "empty_depth")

    def __init__(self, path, message: str, line: int | None = None, kind: str = "corrupt",
                 index: int | None = None):
        super().__init__(path, message, line)
        self.kind = kind
        self.index = index
        self.frame = None  # kind 'empty_depth': the decoded RGBDFrame, for callers that still use it

    def __reduce__(self):
        return (type(self), (self.path, self.reason, self.line, self.kind, self.index))


class ConfigError(DynSlamError):
    """A configuration key is unknown or its value is out of range."""


class OutputError(DynSlamError):
    """The output folder cannot be used (not writable, or not a dynslam run)."""


class TrackingError(DynSlamError):
    """Tracking could not produce a pose where one is required."""


class EvaluationError(DynSlamError):
    """Trajectories cannot be evaluated (too few poses, no matching timestamps)."""
