"""Writing files so that a reader never sees a half-written one, and an interrupted write loses nothing."""

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

try:
    import fcntl
except ImportError:  # Windows has no flock: there a file is not held (hold_exclusively does nothing).
    fcntl = None  # type: ignore[assignment]


def current_umask() -> int:
    """The process's file-mode creation mask (reading it means setting it, so it is set straight back)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ".tmp") -> Iterator[Path]:
    """
    Give a temporary path next to ``path`` to write to; it replaces ``path`` only if the block succeeds.

    Readers therefore see either the old file or the complete new one, never a partial write.

    :param path: the final destination; missing parent folders are created.
    :param suffix: ending of the temporary name (writers such as SB3's ``save`` add their own ending when there is none).
    """
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{final.name}.", suffix=suffix, dir=final.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        # mkstemp makes the file private (0600); the result gets the mode any new file would get under the umask.
        os.chmod(tmp, 0o666 & ~current_umask())
        os.replace(tmp, final)
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomically(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` through :func:`atomic_path`: the old file or the whole new one, never a part."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def save_atomically(model: Any, path: str | os.PathLike) -> None:
    """``model.save`` (an SB3 model) to ``path`` through :func:`atomic_path`."""
    with atomic_path(path, suffix=".zip") as tmp:
        model.save(tmp)


def hold_exclusively(file: IO[Any], what: str) -> None:
    """
    Hold an open file for this process alone until the process closes it or dies (``flock``, which the OS releases
    with the process): a second process that tries to hold it fails at once instead of writing beside the first.

    :param file: an open file (e.g. a job's log, opened for appending).
    :param what: what holding it stands for, for the error (e.g. ``"job offline-hip3-...-seed1"``).
    :raises RuntimeError: another process holds the file.
    """
    if fcntl is None:
        return
    try:
        fcntl.flock(file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise RuntimeError(
            f"{what} is running in another process, which holds {file.name}: let it finish or stop it (a worker process "
            "of a stopped run goes on with its job)"
        ) from None
