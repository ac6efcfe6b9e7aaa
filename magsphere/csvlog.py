"""Reading magnetometer log files (CSV), as ``CONVENTIONS.md`` ("Log files (CSV)") defines them.

A log is a delimited text file with a header row naming the columns:

- ``t`` or ``t_s``: time in seconds (one of them, not both);
- ``mx, my, mz``: the raw magnetometer sample (sensor units);
- optional ``ax, ay, az``: specific force, body frame FRD (all three or none);
- optional ``gx, gy, gz``: body rates in rad/s, FRD (all three or none).

Other columns are ignored. Column names are matched after stripping spaces and
ignoring case; a UTF-8 byte-order mark is allowed. ``columns`` (the CLI's
``--columns t=time,mx=mag_x,...``) maps these roles to other header names. The
delimiter is sniffed from the header: the first of ``,`` ``;`` tab ``|`` that
splits it into the needed columns. Data rows that cannot be used are skipped and
counted by reason, never silently used:

``line_too_long``
    a line longer than :data:`MAX_LINE_CHARS` characters (read in bounded pieces
    and skipped: one giant line never takes more memory than that);
``malformed_csv``
    a line with an unbalanced quote. Each line is one record: a quote never
    runs over the following lines, so they are read (and counted) as usual;
``wrong_field_count``
    the row has a different number of fields than the header;
``missing_value``
    an empty t, mx, my or mz (also ``NA``, ``N/A``, ``null``, ``none``);
``non_numeric``
    t, mx, my or mz is not a plain decimal number (``1.5``, ``-2e-3``, ``nan``,
    ``inf``): Python-only spellings such as ``1_00.5`` or non-ASCII digits are refused;
``non_finite``
    t, mx, my or mz is NaN or infinite;
``bad_accel`` / ``bad_gyro``
    t and the field are fine but an accelerometer (gyro) value is missing, not a
    number or not finite;
``duplicate``
    the same time and field as the previous used row (a repeated record, which the
    service refuses as ``mag_duplicate``).

The first failing check in this order decides a row's reason. Blank lines are
neither data rows nor counted. Rows whose time is less than the previous used
row's are kept in file order and counted in ``non_monotonic_t`` (with their first
line numbers in ``first_non_monotonic_lines``).
"""

from __future__ import annotations

import csv
import math
import os
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

import numpy as np

__all__ = ["COLUMN_ROLES", "MAX_LINE_CHARS", "LogChunk", "LogData", "LogFormatError",
           "LogStats", "SKIP_REASONS", "iter_log", "parse_columns", "read_log"]

#: The reasons under which skipped rows are counted, in the order they are checked.
SKIP_REASONS = (
    "line_too_long",
    "malformed_csv",
    "wrong_field_count",
    "missing_value",
    "non_numeric",
    "non_finite",
    "bad_accel",
    "bad_gyro",
    "duplicate",
)

#: Longest line read (characters, end of line included). A real log row is well
#: under 1 KB; a longer line is skipped (``line_too_long``) in pieces of this size,
#: so memory stays bounded whatever the file holds.
MAX_LINE_CHARS = 65536

_TIME_COLUMNS = ("t", "t_s")
_FIELD_COLUMNS = ("mx", "my", "mz")
_ACCEL_COLUMNS = ("ax", "ay", "az")
_GYRO_COLUMNS = ("gx", "gy", "gz")
#: Roles that ``columns`` (``--columns``) may map to header names.
COLUMN_ROLES = ("t",) + _FIELD_COLUMNS + _ACCEL_COLUMNS + _GYRO_COLUMNS
_MISSING_TOKENS = frozenset({"", "na", "n/a", "null", "none"})
_DELIMITERS = (",", ";", "\t", "|")
_MAX_SKIPPED_LINES = 10
_CHUNK_ROWS = 16384
#: A plain decimal number (what a log writer in any language prints), or nan/inf.
_NUMBER = re.compile(r"\s*[+-]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|nan|inf|infinity)\s*",
                     re.IGNORECASE | re.ASCII)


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
    """A plain decimal number (float() also takes ``1_0`` and non-ASCII digits: refused)."""
    return _NUMBER.fullmatch(text) is not None


def parse_columns(spec: str) -> dict[str, str]:
    """``t=time,mx=mag_x,...`` -> {"t": "time", "mx": "mag_x", ...} (LogFormatError if bad)."""
    out: dict[str, str] = {}
    for part in spec.split(","):
        role, sep, name = part.partition("=")
        role, name = role.strip().lower(), name.strip()
        if not sep or not name:
            raise LogFormatError(f"--columns: {part!r} is not ROLE=NAME (e.g. t=time,mx=mag_x)")
        if role == "t_s":
            role = "t"
        if role not in COLUMN_ROLES:
            raise LogFormatError(f"--columns: unknown role {role!r}; roles are "
                                 f"{', '.join(COLUMN_ROLES)}")
        if role in out:
            raise LogFormatError(f"--columns: role {role!r} given twice")
        out[role] = name
    return out


def _sniff(line: str, columns: Mapping[str, str]) -> str:
    """The delimiter of a header line: the first that splits it into the needed columns."""
    need_t = [columns["t"].lower()] if "t" in columns else list(_TIME_COLUMNS)
    need_m = [columns.get(c, c).lower() for c in _FIELD_COLUMNS]
    for d in _DELIMITERS:
        names = [h.strip().strip('"').lower() for h in line.split(d)]
        if any(t in names for t in need_t) and all(m in names for m in need_m):
            return d
    return ","


def _column_index(
    header: list[str], path: str, line: int, columns: Mapping[str, str] | None = None
) -> tuple[str, list[int], list[int] | None, list[int] | None]:
    """Find the time, field, accel and gyro columns; raise LogFormatError with a clear message."""
    columns = columns or {}
    names = [h.strip().lower() for h in header]
    found = ", ".join(repr(h.strip()) for h in header)
    if all(_is_number(h) for h in names if h):
        raise LogFormatError(
            f"{path}: no header row: line {line} looks like data ({found}); the first line must "
            "name the columns, e.g. t_s,mx,my,mz[,ax,ay,az]"
        )

    def col(role: str) -> str:
        return columns.get(role, role).lower()

    time_names = (col("t"),) if "t" in columns else _TIME_COLUMNS
    field_names = tuple(col(c) for c in _FIELD_COLUMNS)
    required_missing = not any(t in names for t in time_names) or any(
        c not in names for c in field_names
    )
    if required_missing and not columns:
        if len(header) == 1 and len(header[0].split()) > 1:
            raise LogFormatError(
                f"{path}: the header is whitespace-separated; magsphere log files must be "
                "delimited by a comma, semicolon, tab or pipe (header e.g. t_s,mx,my,mz)"
            )
    hint = ("; map other names with --columns, e.g. --columns t=time,mx=mag_x,my=mag_y,"
            "mz=mag_z")
    wanted = time_names + field_names + tuple(
        col(c) for c in _ACCEL_COLUMNS + _GYRO_COLUMNS)
    for name in wanted:
        if names.count(name) > 1:
            raise LogFormatError(f"{path}: column {name!r} appears more than once in the header")
    times = [t for t in time_names if t in names]
    if not times:
        what = (f"time column {time_names[0]!r}" if columns.get("t")
                else "time column 't' (or 't_s', in seconds)")
        raise LogFormatError(f"{path}: missing {what}; columns found: {found}{hint}")
    if len(times) > 1:
        raise LogFormatError(f"{path}: both 't' and 't_s' are present; keep only one time column")
    missing = [c for c in field_names if c not in names]
    if missing:
        raise LogFormatError(
            f"{path}: missing magnetometer column{'s' if len(missing) > 1 else ''} "
            f"{', '.join(repr(c) for c in missing)}; columns found: {found}{hint}"
        )

    def triple(roles: tuple[str, ...], what: str) -> list[int] | None:
        cols = [col(c) for c in roles]
        have = [c for c in cols if c in names]
        if have and len(have) < 3:
            absent = [c for c in cols if c not in names]
            raise LogFormatError(
                f"{path}: {what} columns are incomplete: found "
                f"{', '.join(have)}, missing {', '.join(absent)}; give all of "
                f"{','.join(cols)} or none"
            )
        return [names.index(c) for c in cols] if have else None

    accel = triple(_ACCEL_COLUMNS, "accelerometer")
    gyro = triple(_GYRO_COLUMNS, "gyro")
    core = [names.index(times[0])] + [names.index(c) for c in field_names]
    return ("t" if times[0] not in _TIME_COLUMNS else times[0]), core, accel, gyro


def _classify(values: list[str]) -> str:
    """The reason a group of t/mx/my/mz strings failed to give finite numbers."""
    for v in values:
        if v.strip().lower() in _MISSING_TOKENS:
            return "missing_value"
    for v in values:
        if not _is_number(v):
            return "non_numeric"
    return "non_finite"


def read_log(path: str | os.PathLike[str], columns: Mapping[str, str] | None = None) -> LogData:
    """Read a magnetometer log CSV, streaming it line by line.

    Parameters
    ----------
    path : str or path-like
        The CSV file (UTF-8, header row; delimiter sniffed from the header).
    columns : mapping, optional
        Role -> header name (``{"t": "time", "mx": "mag_x", ...}``).

    Returns
    -------
    LogData
        The usable rows in file order, with the skipped rows counted by reason.

    Raises
    ------
    LogFormatError
        The file is missing, unreadable or not UTF-8 text, empty, has no header,
        lacks a required column, has incomplete accelerometer columns, or has no
        usable row. The message says which and how to fix it.
    """
    src = os.fspath(path)
    st = LogStats(src)
    chunks = list(iter_log(src, st, columns=columns))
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
    """Counters of a streamed read (complete once the chunks are exhausted).

    Filled in by every reader (magsphere.readers), not only the CSV one:
    ``mag_units`` is the unit of the magnetometer values as the log holds them
    ("raw" when the log does not say), ``accel_units`` that of the accelerometer
    ("m/s2", "g", or "" until known), ``notes`` things the user should be told
    (printed on stderr), ``log_calibration`` the calibration the log's own
    autopilot had in force (its parameters), ``position`` / ``size`` how far the
    reading has got (bytes, or records, for progress).
    """

    source: str
    columns: tuple[str, ...] = ()
    time_column: str = ""
    has_accel: bool = False
    has_gyro: bool = False
    rows_total: int = 0
    rows_used: int = 0
    skipped_by_reason: dict[str, int] = field(default_factory=dict)
    first_skipped_lines: list[int] = field(default_factory=list)
    non_monotonic_t: int = 0
    first_non_monotonic_lines: list[int] = field(default_factory=list)
    format: str = "csv"
    mag_units: str = "raw"
    accel_units: str = ""
    notes: list[str] = field(default_factory=list)
    log_calibration: dict | None = None
    position: int = 0
    size: int = 0

    @property
    def rows_skipped(self) -> int:
        return sum(self.skipped_by_reason.values())


@dataclass(frozen=True)
class LogChunk:
    """Consecutive usable rows: t_s (n,) s, raw (n, 3), accel (n, 3) specific force or
    None, gyro (n, 3) rad/s or None (carried for the attitude filter)."""

    t_s: np.ndarray
    raw: np.ndarray
    accel: np.ndarray | None
    gyro: np.ndarray | None = None


def iter_log(path: str | os.PathLike[str], stats: LogStats | None = None,
             chunk_rows: int | None = None,
             columns: Mapping[str, str] | None = None) -> Iterator[LogChunk]:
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
            st.size = os.fstat(fh.fileno()).st_size
        except OSError:
            st.size = 0
        try:
            for data in _read(fh, src, st, chunk_rows or _CHUNK_ROWS, columns or {}):
                a = 4 + (3 if st.has_accel else 0)
                yield LogChunk(
                    t_s=np.ascontiguousarray(data[:, 0]),
                    raw=np.ascontiguousarray(data[:, 1:4]),
                    accel=np.ascontiguousarray(data[:, 4:7]) if st.has_accel else None,
                    gyro=np.ascontiguousarray(data[:, a:a + 3]) if st.has_gyro else None,
                )
        except UnicodeDecodeError as exc:
            raise LogFormatError(f"{src}: not UTF-8 text ({exc.reason})") from None
        except OSError as exc:
            raise LogFormatError(f"{src}: cannot read log file: {exc.strerror or exc}") from None


def _lines(fh, st: LogStats) -> Iterator[str | None]:
    """The file's lines, each at most MAX_LINE_CHARS long; None for a longer line
    (read and dropped in bounded pieces). ``st.position`` counts the characters read."""
    readline = fh.readline
    limit = MAX_LINE_CHARS
    pos = st.position
    while True:
        line = readline(limit)
        if not line:
            st.position = pos
            return
        pos += len(line)
        if len(line) == limit and line[-1] not in "\r\n":
            while True:  # the rest of the giant line, never held whole
                more = readline(limit)
                pos += len(more)
                if not more or more[-1] in "\r\n":
                    break
            st.position = pos
            yield None
            continue
        st.position = pos
        yield line


def _split(line: str, delim: str) -> list[str] | None:
    """The fields of one line (one line = one record); None for an unbalanced quote."""
    if '"' not in line:
        return line.rstrip("\r\n").split(delim)
    try:
        return next(csv.reader([line.rstrip("\r\n")], delimiter=delim, strict=True))
    except (csv.Error, StopIteration):
        return None


def _strict_floats(values: list[str]) -> tuple[float, ...]:
    """float() of each, refusing what only Python reads as a number (ValueError)."""
    for v in values:
        if _NUMBER.fullmatch(v) is None:
            raise ValueError(v)
    return tuple(float(v) for v in values)


def _read(fh, src: str, st: LogStats, chunk_rows: int,
          columns: Mapping[str, str]) -> Iterator[np.ndarray]:
    lines = _lines(fh, st)
    header = None
    line_num = 0
    for line in lines:
        line_num += 1
        if line is None:
            raise LogFormatError(f"{src}: line {line_num} is longer than {MAX_LINE_CHARS} "
                                 "characters; the first line must be the header")
        if line.strip():
            header = line
            break
    if header is None:
        raise LogFormatError(f"{src}: empty file (expected a header such as t_s,mx,my,mz)")
    delim = _sniff(header, columns)
    head = _split(header, delim)
    if head is None:
        raise LogFormatError(f"{src}: the header (line {line_num}) has an unbalanced quote")
    time_column, core, accel_idx, gyro_idx = _column_index(head, src, line_num, columns)
    st.columns = tuple(h.strip() for h in head)
    st.time_column = time_column
    st.has_accel = accel_idx is not None
    st.has_gyro = gyro_idx is not None
    ncols = len(head)
    width = 4 + (3 if accel_idx else 0) + (3 if gyro_idx else 0)
    decimal_comma = delim != ","

    reasons = st.skipped_by_reason
    first_lines = st.first_skipped_lines
    first_back = st.first_non_monotonic_lines
    rows_total = 0
    non_monotonic = 0
    last_t = -math.inf
    last_m: tuple[float, float, float] | None = None
    used = 0
    buf: list[float] = []
    buf_rows = 0
    isfinite = math.isfinite
    commas = 0

    def skip(reason: str, line: int) -> None:
        reasons[reason] = reasons.get(reason, 0) + 1
        if len(first_lines) < _MAX_SKIPPED_LINES:
            first_lines.append(line)

    for text in lines:
        line_num += 1
        if text is None:
            rows_total += 1
            skip("line_too_long", line_num)
            continue
        row = _split(text, delim)
        if row is None:
            rows_total += 1
            skip("malformed_csv", line_num)
            continue
        if not row or (len(row) == 1 and not row[0].strip()):
            continue  # blank line
        rows_total += 1
        if len(row) != ncols:
            skip("wrong_field_count", line_num)
            continue
        plain = text.isascii() and "_" not in text
        try:
            if plain:
                t, mx, my, mz = (float(row[i]) for i in core)
            else:
                t, mx, my, mz = _strict_floats([row[i] for i in core])
        except ValueError:
            values = [row[i] for i in core]
            if decimal_comma and any("," in v for v in values):
                commas += 1
            skip(_classify(values), line_num)
            continue
        if not (isfinite(t) and isfinite(mx) and isfinite(my) and isfinite(mz)):
            skip("non_finite", line_num)
            continue
        extra: tuple[float, ...] = ()
        bad = None
        for idx, reason in ((accel_idx, "bad_accel"), (gyro_idx, "bad_gyro")):
            if idx is None:
                continue
            try:
                if plain:
                    u, v, w = (float(row[i]) for i in idx)
                else:
                    u, v, w = _strict_floats([row[i] for i in idx])
            except ValueError:
                bad = reason
                break
            if not (isfinite(u) and isfinite(v) and isfinite(w)):
                bad = reason
                break
            extra += (u, v, w)
        if bad is not None:
            skip(bad, line_num)
            continue
        if t == last_t and (mx, my, mz) == last_m:
            skip("duplicate", line_num)  # the service refuses it as mag_duplicate
            continue
        buf.append(t)
        buf.append(mx)
        buf.append(my)
        buf.append(mz)
        if extra:
            buf.extend(extra)
        if t < last_t:
            non_monotonic += 1
            if len(first_back) < _MAX_SKIPPED_LINES:
                first_back.append(line_num)
        last_t = t
        last_m = (mx, my, mz)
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
        hint = ""
        if commas:
            hint = (f"; the values use a decimal comma (e.g. in a {_DELIM_NAMES[delim]}-separated "
                    "file): write numbers with a decimal point")
        raise LogFormatError(
            f"{src}: no usable rows: all {rows_total} data rows were skipped ({detail}); "
            f"first at lines {', '.join(map(str, first_lines))}{hint}"
        )


_DELIM_NAMES = {",": "comma", ";": "semicolon", "\t": "tab", "|": "pipe"}
