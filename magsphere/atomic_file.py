"""Atomic replacement of a text file: the one implementation behind the
calibration records (magsphere/persistence.py) and the ``--output`` of ``fit`` and
``replay`` (magsphere/output_file.py).

The text goes to a temporary file ``.magsphere-*.tmp`` in the target's folder,
which the writer holds an exclusive ``flock`` on until it is renamed over the
target (fsync'ed first when durable, the folder fsync'ed after). The lock tells
the start-up sweep (:func:`magsphere.persistence.sweep_temp_files`) that a writer
is alive: only a file whose lock can be taken (its writer was killed: the kernel
releases the lock) is an orphan. On any exception the temporary file is removed
and the target is as it was.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import tempfile
from collections.abc import Iterator
from typing import IO

#: Name pattern of the temporary files (prefix, suffix).
TMP_PREFIX, TMP_SUFFIX = ".magsphere-", ".tmp"


@contextlib.contextmanager
def atomic_text(path: str, *, durable: bool = True, newline: str | None = None,
                mode: int | None = None) -> Iterator[IO[str]]:
    """A text file (UTF-8) that replaces ``path`` when the block ends without an
    exception. ``mode``: permission bits of the new file (None: mkstemp's 0600).
    OSError (and whatever the block raises) propagates, after the cleanup."""
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=TMP_PREFIX, suffix=TMP_SUFFIX, dir=folder)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # held until the file is renamed and closed
        with os.fdopen(fd, "w", encoding="utf-8", newline=newline) as fh:
            yield fh
            if durable:
                fh.flush()
                os.fsync(fh.fileno())
            if mode is not None:
                os.chmod(tmp, mode)
            os.replace(tmp, path)  # before the close: the lock covers the rename
        if durable:
            dfd = os.open(folder, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_text_atomic(path: str, text: str, *, durable: bool = True) -> None:
    """Replace ``path`` with ``text`` atomically (fsync'ed when ``durable``)."""
    with atomic_text(path, durable=durable) as fh:
        fh.write(text)
