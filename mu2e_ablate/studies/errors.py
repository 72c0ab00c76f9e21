"""Errors of the studies that a user can fix (reported in one line by the CLI)."""


class StudyError(ValueError):
    """An Optuna study or validation cannot start: bad storage, missing study, ... (one line)."""
