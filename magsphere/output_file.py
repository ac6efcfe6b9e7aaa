"""Where ``fit`` and ``replay`` write: never over their input, never a torn file,
never a special file replaced (issue 16, items 5 and 6; docs/reliability.md).

Policy for ``--output PATH`` (and ``--rerun-save``):

- PATH is (or links to) an input of the command: refused. A log is never destroyed
  by writing its own output over it.
- PATH is a symbolic link: written through. The link is kept and its target
  replaced atomically (the link is how the user named the file they want).
- PATH is a FIFO, a character or block device, a socket or a directory: refused.
  Replacing it with a regular file would break the device (as root it replaced
  ``/dev/full``), and writing into it cannot be made atomic; stdout redirection
  is the way to send a record to such a thing (``fit`` prints to stdout).
- Otherwise the text goes to a temporary file in the same folder, which is
  flushed, fsync'ed and renamed over PATH only when complete (the writer of the
  calibration records, magsphere/atomic_file.py: its flock keeps the service's
  start-up sweep off a long write in progress). A write error (a
  full disk) removes the temporary file and leaves PATH as it was. An existing
  file keeps its permission bits; a new one gets the usual 0666 less the umask.
"""

from __future__ import annotations

import contextlib
import os
import stat
from collections.abc import Iterable, Iterator
from typing import IO

from magsphere.atomic_file import atomic_text

__all__ = ["OutputError", "atomic_output", "resolve_output"]


class OutputError(Exception):
    """The output cannot or must not be written (the message says why and what to do)."""


def _kind(mode: int) -> str | None:
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISDIR(mode):
        return "a directory"
    return None


def resolve_output(path: str, inputs: Iterable[str] = (), flag: str = "--output") -> str:
    """The regular file to replace for ``path`` (symlinks followed); OutputError if refused."""
    real = os.path.realpath(path)
    try:
        st = os.stat(real)
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise OutputError(f"{flag}: cannot use {path}: {exc.strerror or exc}") from None
    if st is not None:
        kind = _kind(st.st_mode)
        if kind is not None:
            raise OutputError(
                f"{flag}: {path} is {kind}; it is not replaced by a file and is not written "
                "into (give a regular file path; fit writes the record to stdout without "
                "--output, which can be redirected anywhere)")
        for other in inputs:
            try:
                if os.path.samefile(real, other):
                    raise OutputError(
                        f"{flag}: {path} is the input log {other}; writing it would destroy "
                        "the log: choose another output file")
            except FileNotFoundError:
                continue
    return real


@contextlib.contextmanager
def atomic_output(path: str, inputs: Iterable[str] = (), flag: str = "--output",
                  newline: str | None = None) -> Iterator[IO[str]]:
    """A text file that replaces ``path`` (see the module doc) only if the block ends
    without an exception; OutputError for a refused target or a write error."""
    real = resolve_output(path, inputs, flag)
    try:
        mode = stat.S_IMODE(os.stat(real).st_mode)
    except OSError:
        umask = os.umask(0)
        os.umask(umask)
        mode = 0o666 & ~umask
    try:
        with atomic_text(real, newline=newline, mode=mode) as fh:
            yield fh
    except OSError as exc:
        raise OutputError(f"{flag}: cannot write {path}: {exc.strerror or exc}; "
                          "nothing was written (the file is as it was)") from None
