"""Reading magnetometer log files (CSV), as ``CONVENTIONS.md`` ("Log files (CSV)") defines them.

A log is a comma-separated file with a header row naming the columns:

- ``t`` or ``t_s``: time in seconds (one of them, not both);
- ``mx, my, mz``: the raw magnetometer sample (sensor units);
- optional ``ax, ay, az``: specific force in m/s^2, body frame FRD (all three or none).

Other columns are ignored. Column names are matched after stripping spaces and
ignoring case; a UTF-8 byte-order mark is allowed. Data rows that cannot be used
are skipped and counted by reason, never silently used:

``wrong_field_count``
    the row has a different number of fields than the header;
``missing_value``
    an empty t, mx, my or mz (also ``NA``, ``N/A``, ``null``, ``none``);
``non_numeric``
    t, mx, my or mz is not a number;
``non_finite``
    t, mx, my or mz is NaN or infinite;
``bad_accel``
    t and the field are fine but ax, ay or az is missing, not a number or not finite;
``malformed_csv``
    the CSV reader rejected the record (e.g. a field over the csv module's size
    limit), or a quoted field ran over several lines (an unbalanced quote).

The first failing check in this order decides a row's reason. Blank lines are
neither data rows nor counted. Rows whose time is less than the previous used
row's are kept in file order and counted in ``LogData.non_monotonic_t``.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

__all__ = ["LogData", "LogFormatError", "SKIP_REASONS", "read_log"]

#: The reasons under which skipped rows are counted, in the order they are checked.
SKIP_REASONS = (
    "malformed_csv",
    "wrong_field_count",
    "missing_value",
    "non_numeric",
    "non_finite",
    "bad_accel",
)

_TIME_COLUMNS = ("t", "t_s")
_FIELD_COLUMNS = ("mx", "my", "mz")
_ACCEL_COLUMNS = ("ax", "ay", "az")
_MISSING_TOKENS = frozenset({"", "na", "n/a", "null", "none"})
_OTHER_DELIMITERS = ((";", "semicolon"), ("\t", "tab"), ("|", "pipe"))
_MAX_SKIPPED_LINES = 10
_CHUNK_ROWS = 16384


class LogFormatError(ValueError):
    """A log file that cannot be read as a magsphere CSV log (the message says why)."""


@dataclass(frozen=True)
class LogData:
    """The usable samples of one log file, in file order.

    t_s: (N,) time in seconds. raw: (N, 3) raw magnetometer samples (mx, my, mz).
    accel: (N, 3) specific force in m/s^2 (ax, ay, az), or None without those columns.
    source: the path read. rows_total: data rows after the header (blank lines not
    counted). rows_skipped: rows not used, = sum of ``skipped_by_reason`` (keys from
    ``SKIP_REASONS``, only those that occurred). first_skipped_lines: 1-based line
    numbers of the first (up to 10) skipped rows. non_monotonic_t: used rows whose
    time is less than the previous used row's (kept, not reordered). columns: the
    header as found. time_column: "t" or "t_s". The arrays are read-only.
    """

    t_s: np.ndarray
    raw: np.ndarray
    accel: np.ndarray | None
    source: str
    rows_total: int
    rows_skipped: int
    skipped_by_reason: dict[str, int]
    first_skipped_lines: tuple[int, ...]
    non_monotonic_t: int = 0
    columns: tuple[str, ...] = ()
    time_column: str = "t"

    def __post_init__(self) -> None:
        for arr in (self.t_s, self.raw, self.accel):
            if arr is not None:
                arr.setflags(write=False)

    @property
    def samples(self) -> int:
        """Number of usable samples N."""
        return int(self.t_s.shape[0])


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _column_index(
    header: list[str], path: str, line: int
) -> tuple[str, list[int], list[int] | None]:
    """Find the time, field and accel columns; raise LogFormatError with a clear message."""
    names = [h.strip().lower() for h in header]
    found = ", ".join(repr(h.strip()) for h in header)
    if all(_is_number(h) for h in names if h):
        raise LogFormatError(
            f"{path}: no header row: line {line} looks like data ({found}); the first line must "
            "name the columns, e.g. t_s,mx,my,mz[,ax,ay,az]"
        )
    required_missing = not any(t in names for t in _TIME_COLUMNS) or any(
        c not in names for c in _FIELD_COLUMNS
    )
    if required_missing:
        text = ",".join(header)
        counts = [(text.count(d), d, label) for d, label in _OTHER_DELIMITERS]
        n, delim, label = max(counts)
        if n > 0:
            raise LogFormatError(
                f"{path}: the header is {label}-separated ({delim!r}); magsphere log files "
                "must be comma-separated (header e.g. t_s,mx,my,mz[,ax,ay,az])"
            )
        if len(header) == 1 and len(header[0].split()) > 1:
            raise LogFormatError(
                f"{path}: the header is whitespace-separated; magsphere log files must be "
                "comma-separated (header e.g. t_s,mx,my,mz[,ax,ay,az])"
            )
    wanted = _TIME_COLUMNS + _FIELD_COLUMNS + _ACCEL_COLUMNS
    for name in wanted:
        if names.count(name) > 1:
            raise LogFormatError(f"{path}: column {name!r} appears more than once in the header")
    times = [t for t in _TIME_COLUMNS if t in names]
    if not times:
        raise LogFormatError(
            f"{path}: missing time column 't' (or 't_s', in seconds); columns found: {found}"
        )
    if len(times) > 1:
        raise LogFormatError(f"{path}: both 't' and 't_s' are present; keep only one time column")
    missing = [c for c in _FIELD_COLUMNS if c not in names]
    if missing:
        raise LogFormatError(
            f"{path}: missing magnetometer column{'s' if len(missing) > 1 else ''} "
            f"{', '.join(repr(c) for c in missing)}; columns found: {found}"
        )
    have_accel = [c for c in _ACCEL_COLUMNS if c in names]
    if have_accel and len(have_accel) < 3:
        absent = [c for c in _ACCEL_COLUMNS if c not in names]
        raise LogFormatError(
            f"{path}: accelerometer columns are incomplete: found "
            f"{', '.join(have_accel)}, missing {', '.join(absent)}; give all of ax,ay,az or none"
        )
    core = [names.index(times[0])] + [names.index(c) for c in _FIELD_COLUMNS]
    accel = [names.index(c) for c in _ACCEL_COLUMNS] if have_accel else None
    return times[0], core, accel


def _classify(values: list[str]) -> str:
    """The reason a group of t/mx/my/mz strings failed to give finite numbers."""
    for v in values:
        if v.strip().lower() in _MISSING_TOKENS:
            return "missing_value"
    for v in values:
        if not _is_number(v):
            return "non_numeric"
    return "non_finite"


def read_log(path: str | os.PathLike[str]) -> LogData:
    """Read a magnetometer log CSV, streaming it row by row.

    Parameters
    ----------
    path : str or path-like
        The CSV file (UTF-8, comma-separated, header row).

    Returns
    -------
    LogData
        The usable rows in file order, with the skipped rows counted by reason.

    Raises
    ------
    LogFormatError
        The file is missing, unreadable or not UTF-8 text, empty, has no header,
        lacks a required column, has incomplete accelerometer columns, is not
        comma-separated, or has no usable row. The message says which and how to fix it.
    """
    src = os.fspath(path)
    st = LogStats(src)
    chunks = list(iter_log(src, st))
    t = np.concatenate([c.t_s for c in chunks])
    raw = np.concatenate([c.raw for c in chunks])
    accel = np.concatenate([c.accel for c in chunks]) if st.has_accel else None
    ordered = {k: st.skipped_by_reason[k] for k in SKIP_REASONS if k in st.skipped_by_reason}
    return LogData(
        t_s=t, raw=raw, accel=accel, source=src, rows_total=st.rows_total,
        rows_skipped=st.rows_skipped, skipped_by_reason=ordered,
        first_skipped_lines=tuple(st.first_skipped_lines), non_monotonic_t=st.non_monotonic_t,
        columns=st.columns, time_column=st.time_column,
    )


@dataclass
class LogStats:
    """Counters of a streamed read (complete once the chunks are exhausted)."""

    source: str
    columns: tuple[str, ...] = ()
    time_column: str = ""
    has_accel: bool = False
    rows_total: int = 0
    rows_used: int = 0
    skipped_by_reason: dict[str, int] = field(default_factory=dict)
    first_skipped_lines: list[int] = field(default_factory=list)
    non_monotonic_t: int = 0

    @property
    def rows_skipped(self) -> int:
        return sum(self.skipped_by_reason.values())


@dataclass(frozen=True)
class LogChunk:
    """Consecutive usable rows: t_s (n,) s, raw (n, 3), accel (n, 3) m/s^2 or None."""

    t_s: np.ndarray
    raw: np.ndarray
    accel: np.ndarray | None


def iter_log(path: str | os.PathLike[str], stats: LogStats | None = None,
             chunk_rows: int | None = None) -> Iterator[LogChunk]:
    """Stream a log in chunks of usable rows (flat memory for logs of any size).

    ``stats`` (optional, filled in as rows are read) holds the counters; the same
    errors as :func:`read_log` are raised, the "no usable rows" one at the end.
    """
    src = os.fspath(path)
    st = stats if stats is not None else LogStats(src)
    st.source = src
    try:
        fh = open(src, encoding="utf-8-sig", newline="")
    except FileNotFoundError:
        raise LogFormatError(f"{src}: log file not found") from None
    except IsADirectoryError:
        raise LogFormatError(f"{src}: is a directory, not a log file") from None
    except OSError as exc:
        raise LogFormatError(f"{src}: cannot open log file: {exc.strerror or exc}") from None
    with fh:
        try:
            for data in _read(fh, src, st, chunk_rows or _CHUNK_ROWS):
                yield LogChunk(
                    t_s=np.ascontiguousarray(data[:, 0]),
                    raw=np.ascontiguousarray(data[:, 1:4]),
                    accel=np.ascontiguousarray(data[:, 4:7]) if st.has_accel else None,
                )
        except UnicodeDecodeError as exc:
            raise LogFormatError(f"{src}: not UTF-8 text ({exc.reason})") from None
        except OSError as exc:
            raise LogFormatError(f"{src}: cannot read log file: {exc.strerror or exc}") from None


def _read(fh, src: str, st: LogStats, chunk_rows: int) -> Iterator[np.ndarray]:
    reader = csv.reader(fh)
    header = None
    for row in reader:
        if any(c.strip() for c in row):
            header = row
            break
    if header is None:
        raise LogFormatError(f"{src}: empty file (expected a header such as t_s,mx,my,mz)")
    time_column, core, accel_idx = _column_index(header, src, reader.line_num)
    st.columns = tuple(h.strip() for h in header)
    st.time_column = time_column
    st.has_accel = accel_idx is not None
    ncols = len(header)
    width = 4 + (3 if accel_idx else 0)
    wanted = core + (accel_idx or [])

    reasons = st.skipped_by_reason
    first_lines = st.first_skipped_lines
    rows_total = 0
    non_monotonic = 0
    last_t = -math.inf
    used = 0
    buf: list[float] = []
    buf_rows = 0
    isfinite = math.isfinite
    prev_line = reader.line_num

    def skip(reason: str, line: int) -> None:
        reasons[reason] = reasons.get(reason, 0) + 1
        if len(first_lines) < _MAX_SKIPPED_LINES:
            first_lines.append(line)

    it = iter(reader)
    while True:
        try:
            row = next(it)
        except StopIteration:
            break
        except csv.Error:
            rows_total += 1
            skip("malformed_csv", reader.line_num)
            prev_line = reader.line_num
            continue
        line = reader.line_num
        spanned = line - prev_line > 1
        prev_line = line
        if not row or (len(row) == 1 and not row[0].strip()):
            continue  # blank line
        rows_total += 1
        if spanned and (len(row) != ncols or any("\n" in row[i] or "\r" in row[i] for i in wanted)):
            skip("malformed_csv", line)  # an unbalanced quote ran over several lines
            continue
        if len(row) != ncols:
            skip("wrong_field_count", line)
            continue
        try:
            t, mx, my, mz = (float(row[i]) for i in core)
        except ValueError:
            skip(_classify([row[i] for i in core]), line)
            continue
        if not (isfinite(t) and isfinite(mx) and isfinite(my) and isfinite(mz)):
            skip("non_finite", line)
            continue
        if accel_idx is not None:
            try:
                ax, ay, az = (float(row[i]) for i in accel_idx)
            except ValueError:
                skip("bad_accel", line)
                continue
            if not (isfinite(ax) and isfinite(ay) and isfinite(az)):
                skip("bad_accel", line)
                continue
            buf.extend((t, mx, my, mz, ax, ay, az))
        else:
            buf.extend((t, mx, my, mz))
        if t < last_t:
            non_monotonic += 1
        last_t = t
        buf_rows += 1
        if buf_rows == chunk_rows:
            st.rows_total, st.rows_used, st.non_monotonic_t = rows_total, used + buf_rows, (
                non_monotonic)
            used += buf_rows
            yield np.array(buf, dtype=float).reshape(buf_rows, width)
            buf.clear()
            buf_rows = 0
    st.rows_total, st.non_monotonic_t = rows_total, non_monotonic
    if buf_rows:
        used += buf_rows
        st.rows_used = used
        yield np.array(buf, dtype=float).reshape(buf_rows, width)
    if rows_total == 0:
        raise LogFormatError(f"{src}: the header is there but no data rows follow it")
    if used == 0:
        detail = ", ".join(f"{k}: {v}" for k, v in reasons.items())
        raise LogFormatError(
            f"{src}: no usable rows: all {rows_total} data rows were skipped ({detail}); "
            f"first at lines {', '.join(map(str, first_lines))}"
        )
