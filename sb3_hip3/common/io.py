"""Writing files so that a reader never sees a half-written one, and an interrupted write loses nothing."""

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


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
        os.replace(tmp, final)
    finally:
        tmp.unlink(missing_ok=True)
