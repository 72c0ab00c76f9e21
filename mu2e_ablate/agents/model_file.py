"""A run's trained model file (``model.zip``, SB3's and SBX's format) checked before it is
loaded, so that a truncated, overwritten or foreign file is one line naming it on every
command that reads one (``figures``, ``spills --record``, ``robustness``, ``export``,
``quantize``), not a traceback from inside the library's unpickling.

Import-light (``zipfile`` only): ``experiment.record_sets`` checks a table's model files with
it before any numerics are imported.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

from mu2e_ablate.errors import ModelFileError


def _fix(path: Path) -> str:
    return (
        f"accepted the model.zip its run wrote; delete {path.parent} and rerun its sweep to "
        "train it again"
    )


def check_model_file(path: Path) -> None:
    """``path`` is a whole zip archive (SB3's model format), each member's CRC as stored.

    Raises:
        ModelFileError: naming ``path``, what is wrong and what to do.
    """
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
            members = set(archive.namelist())
    except (zipfile.BadZipFile, EOFError, OSError) as err:
        why = err.strerror if isinstance(err, OSError) and err.strerror else "not a zip archive"
        raise ModelFileError(
            f"model file {path} is corrupt ({why}: truncated or overwritten): {_fix(path)}"
        ) from None
    if bad is not None:
        raise ModelFileError(
            f"model file {path} is corrupt (member {bad} fails its CRC): {_fix(path)}"
        )
    if "data" not in members:
        # Every model SB3's save_to_zip_file writes (and SBX's, which is SB3's) holds "data":
        # a zip without it is someone else's archive, which SB3's load would fail on deep in
        # its unpickling.
        raise ModelFileError(
            f"model file {path} is not a whole saved model (truncated, or a zip without the "
            f"'data' member stable-baselines3 writes): {_fix(path)}"
        )


def foreign_model(path: Path, algo: str, err: Exception) -> ModelFileError:
    """The one-line error for a whole zip that the library could not load as an ``algo``
    model (another algorithm's, another library version's, a hand-made archive)."""
    why = f"{type(err).__name__}: {err}".splitlines()[0][:200]
    return ModelFileError(
        f"model file {path} cannot be loaded as a {algo} model ({why}): {_fix(path)}"
    )
