"""Exception hierarchy of :mod:`mpcmerge`.

Every error the library raises on bad input or a failed external step is one of these. Each also
subclasses the matching built-in, so ``except ValueError`` keeps working for callers that do not
know the library.
"""

from __future__ import annotations

__all__ = [
    "CacheError",
    "ConfigError",
    "DataFormatError",
    "ModelFormatError",
    "MpcMergeError",
    "OutputError",
    "SimulationError",
    "WorkerError",
]


class MpcMergeError(Exception):
    """Base class of every error raised by mpcmerge."""


class ConfigError(MpcMergeError, ValueError):
    """A configuration value or file is invalid (names the field, the value and what is valid)."""


class DataFormatError(MpcMergeError, ValueError):
    """An input file or table does not follow its format (names the file, column and first bad row)."""


class ModelFormatError(DataFormatError):
    """A saved model file is corrupted, of another kind, or from an incompatible format version."""


class SimulationError(MpcMergeError, RuntimeError):
    """An external simulator (SUMO, netconvert) failed or is not installed."""


class CacheError(MpcMergeError, RuntimeError):
    """A cached derived file is unreadable or does not match its manifest."""


class OutputError(MpcMergeError, OSError):
    """An output could not be written (full disk, read-only folder, no permission); names the path.

    Nothing is left under the final name: the temporary file of the write is removed.
    """


class WorkerError(MpcMergeError, RuntimeError):
    """A worker process of a pool died (killed or crashed) before returning its result."""
