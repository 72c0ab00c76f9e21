"""Failures the command line reports in one line, kept in an import-light module so that
``cli.main`` can catch them without importing the numerics (torch, SB3) first: a bad
override then costs a process its config's imports only.

Beside these, ``config.bounds.ConfigError``, ``experiment.records.RecordError`` and
``experiment.locks.RunLocked`` live with the (equally light) code that raises them.
"""

from __future__ import annotations


class GainsError(ValueError):
    """A gains file is missing, corrupt or tuned for another simulator (one-line message)."""


class StudyError(ValueError):
    """An Optuna study or validation cannot start: bad storage, missing study, ... (one line)."""


class RunFailed(RuntimeError):
    """A run stopped with an error; its record says ``failed`` (exit code 1)."""


class ExportError(ValueError):
    """An export that cannot be written: a directory in the way, a build C cannot hold (one line)."""


class SpillFileError(ValueError):
    """A spill file or a calibration that cannot be used: one line naming the file, the line
    and what is accepted."""


class ModelFileError(ValueError):
    """A trained model file (``model.zip``) that cannot be loaded: truncated, overwritten or
    not a model of the algorithm its record names (one line naming the file)."""
