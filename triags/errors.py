"""User-facing errors.

Anything a user can cause (a missing folder, a broken file, an impossible option) raises a
``TriagsError`` subclass with a message that names the file and the problem. The CLI prints the
message without a traceback (``--debug`` shows it) and exits non-zero.
"""


class TriagsError(Exception):
    """An error the user can fix; its message is shown as is."""


class DatasetError(TriagsError, ValueError):
    """A scene folder or file is missing, malformed or inconsistent."""


class ConfigError(TriagsError, ValueError):
    """An option or config value is invalid."""


class BackendError(TriagsError, RuntimeError):
    """A requested compute backend (C++ CPU kernels, CUDA) is not available or failed to build."""


class OutputError(TriagsError, OSError):
    """An output cannot be written (a file where a folder should be, a read-only disk, a full
    disk, a writer that reported failure)."""


class CaptureError(TriagsError):
    """Photos or a video cannot be turned into a posed scene (unreadable input, too few images,
    structure from motion registering too few of them)."""


class CheckpointError(TriagsError):
    """A checkpoint cannot be used (corrupt, foreign, from another scene or configuration)."""
