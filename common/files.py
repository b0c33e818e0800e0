"""Output folders and files: checked before a run, written whole or not at all, secrets private.

* :func:`check_out_dir` / :func:`check_out_file` run before any work starts: a folder that
  cannot be created or written (under a regular file, read-only) is a :class:`ConfigError`
  naming the option, so a long run never fails at its very end.
* :func:`write_atomic` writes a temporary file beside the target and renames it over the target
  (``os.replace`` is atomic on POSIX): a reader sees the old file or the new one, never half of
  one, and a crash leaves at most a ``.tmp-*`` file that no one mistakes for a result.
* :func:`write_private` does the same with mode 0600 from the first byte (no window in which a
  secret is world-readable); :func:`private_dir` makes a folder 0700 for such files.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

from common.config import ConfigError

PUBLIC_MODE = 0o644
PRIVATE_MODE = 0o600
PRIVATE_DIR_MODE = 0o700


def is_file(path: str | Path) -> bool:
    """``Path.is_file`` that answers False for a path the system refuses (too long, NUL)."""
    try:
        return Path(path).is_file()
    except (OSError, ValueError):
        return False


def is_dir(path: str | Path) -> bool:
    """``Path.is_dir``, False for a path the system refuses."""
    try:
        return Path(path).is_dir()
    except (OSError, ValueError):
        return False


def check_out_dir(path: str | Path, option: str = "--out", shown: str | None = None) -> Path:
    """Create ``path`` (and its parents) and check that files can be written in it.

    ``shown``: the value named in the error (the file, when checking a file's folder)."""
    p = Path(path)
    path = str(path) if shown is None else shown
    if str(p) == "" or "\x00" in str(p):
        raise ConfigError(option, path, "a folder path is required")
    try:
        for q in [p, *p.parents]:  # the first thing on the way that exists must be a folder
            if q.exists() or q.is_symlink():
                if not q.is_dir():
                    what = ("is a file" if q == p and shown is None
                            else f"is under {q}, which is a file")
                    raise ConfigError(option, path, f"{what}: a folder is required")
                break
        p.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-check-", dir=p)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise ConfigError(option, path, f"cannot write there ({e.strerror or e}): a "
                                             "writable folder is required") from None
    return p


def check_out_file(path: str | Path, option: str) -> Path:
    """The folder of ``path`` as :func:`check_out_dir`; ``path`` itself must not be a folder."""
    p = Path(path)
    if str(path) in ("", ".") or str(path).endswith(os.sep) or is_dir(p):
        raise ConfigError(option, str(path), "a file path is required, not a folder")
    folder = check_out_dir(p.parent, option, str(path))
    if len(os.fsencode(p.name)) > os.pathconf(folder, "PC_NAME_MAX"):
        raise ConfigError(option, str(path), "the file name is too long for its folder")
    return p


@contextlib.contextmanager
def atomic_path(path: str | Path, *, mode: int = PUBLIC_MODE) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; renamed over ``path`` on success only."""
    target = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.tmp-", dir=target.parent)
    os.close(fd)
    try:
        os.chmod(tmp, mode)
        yield Path(tmp)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_atomic(path: str | Path, data: str | bytes, *, mode: int = PUBLIC_MODE) -> Path:
    """Write ``data`` to ``path`` whole (temporary file + rename), with ``mode``."""
    with atomic_path(path, mode=mode) as tmp, open(tmp, "wb") as f:
        f.write(data.encode() if isinstance(data, str) else data)
        f.flush()
        os.fsync(f.fileno())
    return Path(path)


def write_private(path: str | Path, data: str | bytes) -> Path:
    """:func:`write_atomic` with mode 0600: for keys, passwords and what contains them."""
    return write_atomic(path, data, mode=PRIVATE_MODE)


def private_dir(path: str | Path) -> Path:
    """A folder only its owner can enter (0700), made if missing, tightened if it exists."""
    p = Path(path)
    p.mkdir(parents=True, exist_ok=True, mode=PRIVATE_DIR_MODE)
    os.chmod(p, PRIVATE_DIR_MODE)
    return p


def save_with(path: str | Path, save: Callable[[Path], None], *, mode: int = PUBLIC_MODE) -> Path:
    """Let ``save(tmp)`` write a file (a figure, say), then rename it over ``path``."""
    with atomic_path(path, mode=mode) as tmp:
        save(tmp)
    return Path(path)
