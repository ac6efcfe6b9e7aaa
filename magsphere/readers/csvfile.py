"""CSV logs (magsphere/csvlog.py): ``--columns`` mapping, delimiter sniffed."""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING

from magsphere.csvlog import LogChunk, LogStats, iter_log

if TYPE_CHECKING:
    from magsphere.readers import ReadOptions


def read(path: str, stats: LogStats, opts: ReadOptions) -> Iterator[LogChunk]:
    """The CSV's usable rows; units as the file has them ("raw" unless ``--units``)."""
    yield from iter_log(path, stats, columns=opts.columns)
