"""Where a run writes, checked before any work: a directory the run can create, or one ConfigError naming it.

A run directory is ``--run-dir`` or ``runs/<name>[-<kind>]-<time>`` (``runner.new_run_dir``). What the file
system would refuse (a parent that is a file or not writable, a name longer than the file system allows) is
judged from the deepest existing parent, without creating anything, so that a refused run leaves nothing
behind; an OSError the runner still meets while creating the directory is told apart by its file name
(``creation_error``).
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

from omegaconf import DictConfig

from .config import ConfigError
from .runner import check_run_dir, new_run_dir

__all__ = ["run_directory", "check_creatable", "creation_error"]


def check_creatable(path: Path) -> None:
    """Raise OSError (errno, message, the path at fault) where making directory ``path`` with its missing
    parents, and files in it, would fail: the deepest existing parent must be a writable directory, and
    every missing name must fit the file system's NAME_MAX, the whole path its PATH_MAX."""
    existing, missing = path, []
    while not existing.exists():  # raises OSError itself for some paths (ENAMETOOLONG on Python 3.11)
        missing.append(existing.name)
        existing = existing.parent
    if not existing.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), str(existing))
    if not os.access(existing, os.W_OK | os.X_OK):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(existing))
    name_max = os.pathconf(existing, "PC_NAME_MAX")
    for name in missing:
        if len(os.fsencode(name)) > name_max:
            raise OSError(
                errno.ENAMETOOLONG, f"{os.strerror(errno.ENAMETOOLONG)} (a name over {name_max} bytes)", str(path)
            )
    if len(os.fsencode(os.path.abspath(path))) >= os.pathconf(existing, "PC_PATH_MAX"):
        raise OSError(errno.ENAMETOOLONG, os.strerror(errno.ENAMETOOLONG), str(path))


def _error(path: Path | str, e: OSError, given: bool) -> ConfigError:
    where = f"--run-dir {path}" if given else f"run directory {path}"
    hint = "" if given else "; it is runs/<name>-<time>: shorten config key 'name' or pass --run-dir"
    at = f" ({e.filename})" if e.filename is not None and str(e.filename) != str(path) else ""
    return ConfigError(f"{where}: cannot be created: {e.strerror or e}{at}{hint}")


def run_directory(cfg: DictConfig, given: Path | None, kind: str = "") -> Path:
    """``given`` (--run-dir), or a new ``runs/<name>[-<kind>]-<time>``: checked to be new or empty
    (``runner.check_run_dir``) and creatable (``check_creatable``); ConfigError naming the path (and the
    option or key it comes from) otherwise."""
    path = given
    try:
        if path is None:
            path = new_run_dir(cfg, kind=kind)
        check_run_dir(path)
        check_creatable(path)
    except OSError as e:
        raise _error(path if path is not None else e.filename, e, given is not None) from None
    return path


def creation_error(e: OSError, path: Path, given: bool) -> ConfigError | None:
    """The ConfigError for ``e`` when it arose creating ``path`` (its file name is ``path`` or a parent of
    it: nothing was written), else None (an error inside a started run is the run's own)."""
    if e.filename is None or Path(e.filename) not in (path, *path.parents):
        return None
    return _error(path, e, given)
