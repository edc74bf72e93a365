"""Exceptions and warnings shared by every stage.

Every error a user can trigger with bad input derives from :class:`LogospError`, so the
command line can print one clear line instead of a traceback.
"""

from sklearn.exceptions import ConvergenceWarning as _SklearnConvergenceWarning

__all__ = [
    "LogospError",
    "InputError",
    "CorruptFileError",
    "ConfigError",
    "MemoryLimitError",
    "WriteError",
    "WorkerLostError",
    "CheckpointLostError",
    "ConvergenceWarning",
]


class LogospError(Exception):
    """Base class of the errors logosp raises for bad input, files or configuration."""


class InputError(LogospError, ValueError):
    """An array or argument is not what the function needs (shape, dtype, values)."""


class CorruptFileError(LogospError, OSError):
    """A file exists but cannot be read: truncated, corrupt, or of the wrong format.

    The message always names the file.
    """


class ConfigError(LogospError, ValueError):
    """A configuration, preset or command-line override is invalid."""


class MemoryLimitError(LogospError, MemoryError):
    """An allocation would exceed the memory available; raised before it is made.

    The message names the size needed, the memory available and the setting to change.
    """


class WriteError(LogospError, OSError):
    """Writing a file failed (disk full, permissions, ...); the previous version of the file
    (or of the scene) is left as it was, and the message says so."""


class WorkerLostError(LogospError, RuntimeError):
    """A worker process holding part of a computation died or stopped answering.

    The message names the worker, the stage it was lost in and, for an out-of-memory death,
    the setting to change.

    Attributes
    ----------
    workers : tuple of int
        Numbers of the workers lost (their row blocks).
    stage : str
        The stage that was running.
    out_of_memory : bool
        Whether the worker was killed for its memory use.
    """

    def __init__(self, message: str, workers=(), stage: str = "", out_of_memory: bool = False):
        super().__init__(message)
        self.workers = tuple(int(w) for w in workers)
        self.stage = str(stage)
        self.out_of_memory = bool(out_of_memory)

    def __reduce__(self):  # picklable with its attributes (Ray ships errors between processes)
        return (type(self), (str(self), self.workers, self.stage, self.out_of_memory))


class CheckpointLostError(LogospError, OSError):
    """A checkpoint a resumed computation needs is gone or unreadable (its node's disk
    lost, the file removed or truncated). The message names the file; the computation
    starts again from the beginning instead of resuming."""


class ConvergenceWarning(_SklearnConvergenceWarning):
    """An iterative solver stopped before reaching its tolerance.

    A subclass of scikit-learn's ``ConvergenceWarning`` (itself a ``UserWarning``), so filters
    written for scikit-learn estimators also catch the grouper's warnings.
    """
