"""On-disk cache of solved value functions, keyed by recipe fingerprint.

The cache folder is ``$DUALGUARD_CACHE`` or ``~/.cache/dualguard``. A file is reused
only while its fingerprint matches the recipe the caller asks for; anything else is
rebuilt (the stale file is replaced atomically, never half-written). Processes that ask
for the same missing file at once build it once: the first holds a lock beside it
(``NAME.npz.lock``) while it builds, and the others wait for that file and load it.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
from typing import Callable, Iterator

try:
    import fcntl
except ImportError:  # not POSIX: concurrent processes may each build the same file
    fcntl = None

from dualguard.grid import ValueGrid
from dualguard.value_file import StaleValueFileError, ValueFile, fingerprint, load_value_file, save_value_file


def cache_dir() -> pathlib.Path:
    """The cache folder (created on demand)."""
    root = os.environ.get("DUALGUARD_CACHE")
    path = pathlib.Path(root) if root else pathlib.Path.home() / ".cache" / "dualguard"
    try:
        path.mkdir(parents=True, exist_ok=True)
        if not path.is_dir():
            raise NotADirectoryError(20, "not a folder")
    except OSError as err:
        where = f"DUALGUARD_CACHE={root}" if root else str(path)
        raise OSError(err.errno, f"{where}: cannot keep the BRT cache there ({err.strerror})") from None
    return path


def cached_path(name: str, recipe: dict) -> pathlib.Path:
    """Where the cache keeps the value file of ``recipe`` under the stem ``name``."""
    return cache_dir() / f"{name}-{fingerprint(recipe)}.npz"


def cached_value_file(name: str, recipe: dict, build: Callable[[], tuple[ValueGrid, dict]],
                      path: pathlib.Path | None = None, rebuild: bool = False,
                      log: Callable[[str], None] = print) -> ValueFile:
    """Loads the value file for ``recipe`` or builds and stores it.

    In the cache folder a damaged or stale file is rebuilt, saying why. A file at an
    explicit ``path`` is the caller's: one that is not a value file is never
    overwritten, and one built from another recipe only with ``rebuild``.

    Args:
        name: file stem inside the cache (e.g. the track name).
        recipe: everything that determines the result; its fingerprint is the key.
        build: returns ``(grid, info)`` when a (re)build is needed.
        path: explicit file location instead of the cache folder.
        rebuild: build even if a matching file exists.

    Raises:
        ValueError: an explicit ``path`` holds something other than a value file.
        StaleValueFileError: an explicit ``path`` holds another recipe's file, without ``rebuild``.
    """
    fp = fingerprint(recipe)
    explicit = path is not None
    path = pathlib.Path(path) if explicit else cached_path(name, recipe)
    found = _reusable(path, fp, explicit, rebuild, log)  # no lock: reading a cached file writes nothing
    if found is not None:
        return found
    with contextlib.nullcontext() if explicit else _build_lock(path, log):
        if not explicit and not rebuild:  # another process may have built it while we waited
            found = _reusable(path, fp, explicit=False, rebuild=False, log=lambda message: None)
            if found is not None:
                return found
        grid, info = build()
        save_value_file(path, grid, recipe, info)
    return load_value_file(path, expected_fingerprint=fp)


def _reusable(path: pathlib.Path, fp: str, explicit: bool, rebuild: bool,
              log: Callable[[str], None]) -> ValueFile | None:
    """The value file at ``path`` if it holds the recipe ``fp`` and no ``rebuild`` is asked
    for; None if it must be (re)built.

    Raises for an explicit ``path`` that holds no value file, or (without ``rebuild``)
    another recipe's.
    """
    if not path.exists():
        return None
    try:
        found = load_value_file(path, expected_fingerprint=fp)
    except StaleValueFileError as err:
        if explicit and not rebuild:
            raise StaleValueFileError(f"{err} Or pass --rebuild to replace it.") from None
        log(f"rebuilding {path}: {err}")
    except ValueError as err:
        if explicit:
            raise ValueError(f"{err}; refusing to overwrite it with a value file") from None
        log(f"rebuilding {path}: {err}")
    else:
        return None if rebuild else found
    return None


@contextlib.contextmanager
def _build_lock(path: pathlib.Path, log: Callable[[str], None]) -> Iterator[None]:
    """Holds an exclusive lock on ``NAME.npz.lock`` beside ``path`` (waiting, and saying so,
    while another process holds it). The lock file stays: removing it could let a third
    process lock a new file while a second still waits on the old one."""
    if fcntl is None:
        yield
        return
    with open(path.with_name(path.name + ".lock"), "a") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log(f"waiting for another process building {path}")
            fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
