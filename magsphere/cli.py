"""The ``magsphere`` command line (CONVENTIONS.md, "Command line").

Subcommands:

``fit FILE``
    Calibration record of a whole log (JSON on stdout, or ``--output``).
``replay FILE --output OUT.csv``
    Every sample through the online estimator in order; one CSV row per sample.
``demo``
    A simulated vehicle through the online estimator (no hardware).
``run --config FILE``
    The calibration service (Zenoh or CAN in and out).
``simulate``
    A simulated vehicle publishing raw frames (Zenoh, or a CAN log file).
``export CAL.json --format ardupilot|px4|ros|json``
    The calibration as an autopilot's parameter file (docs/exports.md).

Exit codes: 0 a calibration is in force ("accepted"); 3 the log gives no
acceptable calibration (the record or stderr says why); 2 unreadable input,
unusable arguments or settings.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import os
import sys
from collections.abc import Iterator
from datetime import UTC, date, datetime
from typing import Any

import numpy as np

from magsphere import __version__, demo, run, simulate
from magsphere.csvlog import LogChunk, LogFormatError, LogStats, parse_columns
from magsphere.extras import MissingExtra, extra_for, require
from magsphere.online.config import ConfigError, EstimatorConfig
from magsphere.online.estimator import Decision, OnlineCalibrator
from magsphere.online.output_stage import HeadingOutputStage
from magsphere.online.record import FORMAT, to_record
from magsphere.online.spread_record import spread_for
from magsphere.online.types import Calibration, CalibrationError, InvalidSample
from magsphere.output_file import OutputError, atomic_output, resolve_output
from magsphere.persistence import load_calibration, record_json
from magsphere.progress import Progress
from magsphere.readers import FORMATS, ReadOptions, open_log
from magsphere.readers.units import MAG_UNITS, parse_mount
from magsphere.settings import load_estimator_config

#: Most points a fit report plots (a log is subsampled to this many).
_REPORT_MAX_POINTS = 200_000

EXIT_OK = 0
EXIT_ERROR = 2
EXIT_NO_CALIBRATION = 3

#: First columns of the replay CSV, fixed by CONVENTIONS.md; then the extras.
REPLAY_COLUMNS = ("t", "state", "heading_deg", "cx", "cy", "cz", "offset_x", "offset_y", "offset_z")
#: uncertainty_deg: the sample's own total 1-sigma; disturbed: 0/1 (CONVENTIONS.md,
#: "Per-sample uncertainty"; online.output_stage).
REPLAY_EXTRA_COLUMNS = ("uncertainty_deg", "model", "disturbed")
#: Replay's output stage: 1-sigma heading error (deg) taken for a calibration whose
#: record carries no spread (``--calibration`` of an older or foreign record), the
#: service's ``output.fallback_calibration_sigma_deg`` default.
REPLAY_FALLBACK_CALIBRATION_SIGMA_DEG = 1.0


class _UsageError(Exception):
    """A problem with the input or the arguments: message on stderr, exit 2."""


# ----------------------------------------------------------------- helpers
def _err(text: str) -> None:
    print(text, file=sys.stderr)


def _now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text!r}")
    return value


def _fmt(value: float | None) -> str:
    """A derived float for the CSV ('%.9g'); empty for None."""
    return "" if value is None else f"{value:.9g}"


def _fmt_t(value: float) -> str:
    """A time stamp: shortest text that reads back to the same float (keeps input precision)."""
    return repr(float(value))


def _load_config(path: str | None) -> EstimatorConfig:
    if path is None:
        return EstimatorConfig()
    try:
        return load_estimator_config(path)
    except ConfigError as exc:
        raise _UsageError(f"--config: {exc}") from None


def _read_options(args: argparse.Namespace) -> ReadOptions:
    """The reader options of fit / replay (CONVENTIONS.md, "Readers")."""
    try:
        return ReadOptions(
            format=args.format, instance=args.instance, topic=args.topic,
            columns=parse_columns(args.columns) if args.columns else None,
            units=args.units, scale=args.scale, accel_units=args.accel_units,
            mount=parse_mount(args.mount) if args.mount else None,
        )
    except LogFormatError as exc:
        raise _UsageError(str(exc)) from None


def _stream_log(args: argparse.Namespace) -> tuple[LogStats, Iterator[LogChunk]]:
    """Open a log for streaming (flat memory); format errors surface here, at once."""
    path = args.file
    try:
        stats, chunks = open_log(path, _read_options(args))
        first = next(chunks)
    except StopIteration:
        raise _UsageError(f"cannot read log: {path}: no usable samples") from None
    except (LogFormatError, OSError) as exc:
        raise _UsageError(f"cannot read log: {exc}") from None
    _flush_notes(stats)

    def all_chunks() -> Iterator[LogChunk]:
        yield first
        try:
            yield from chunks
        except (LogFormatError, OSError) as exc:
            raise _UsageError(f"cannot read log: {exc}") from None

    return stats, all_chunks()


def _load_calibration(path: str, what: str = "--calibration") -> Calibration:
    """The record of --calibration (the same reader as the service's warm start)."""
    try:
        cal = load_calibration(path)
    except CalibrationError as exc:
        raise _UsageError(f"{what}: {exc}") from None
    if cal is None:
        raise _UsageError(f"{what}: {path}: file not found")
    return cal


def _skipped_text(log: LogStats) -> str:
    if not log.rows_skipped:
        return "0 rows skipped"
    detail = ", ".join(f"{k} {v}" for k, v in log.skipped_by_reason.items())
    if not log.first_skipped_lines:
        return f"{log.rows_skipped} records skipped ({detail})"
    lines = ", ".join(map(str, log.first_skipped_lines))
    return f"{log.rows_skipped} rows skipped ({detail}; first at lines {lines})"


def _flush_notes(log: LogStats) -> None:
    """The reader's notes so far on stderr (each once)."""
    for note in log.notes:
        _err(f"note: {note}")
    log.notes.clear()


def _order_note(log: LogStats) -> None:
    """Notes of the end of the reading; out-of-order time stamps: kept in file order,
    and said (with where)."""
    _flush_notes(log)
    if log.non_monotonic_t:
        where = ""
        if log.first_non_monotonic_lines:
            where = f" (first at lines {', '.join(map(str, log.first_non_monotonic_lines))})"
        _err(f"note: {log.non_monotonic_t} samples have a time before the previous sample's"
             f"{where}; they are used in file order")


def _input_keys(log: LogStats) -> dict[str, Any]:
    """Record keys saying what the input was (only when the log's unit is known, so a
    plain CSV's record is as before): raw and calibrated units, the log's own
    calibration (its autopilot's parameters)."""
    keys: dict[str, Any] = {}
    if log.mag_units != "raw":
        keys["raw_units"] = "uT"  # offset and matrix input: the samples converted to uT
        keys["input_units"] = log.mag_units
    if log.log_calibration is not None:
        keys["log_calibration"] = log.log_calibration
    return keys


def _field_settings(
    args: argparse.Namespace, initial: Calibration | None = None
) -> tuple[float | None, str]:
    """(field_strength, units) for the estimator from the arguments (and a warm start).

    F is in uT: the magnetometer is converted to uT whenever its unit is known
    (``--units`` or the log's own); an unknown ("raw") input is taken as it is.
    """
    if args.field_strength is not None:
        units = "uT"
        if initial is not None and (
            initial.units != units
            or not math.isclose(initial.field_strength, args.field_strength, rel_tol=1e-9)
        ):
            _err(
                f"note: the stored calibration is for F = {initial.field_strength:g} "
                f"{initial.units}; new fits use F = {args.field_strength:g} {units}"
            )
        return args.field_strength, units
    if initial is not None and initial.units != "raw":
        return initial.field_strength, initial.units
    return None, "uT"


def _inclination(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and -90.0 < value < 90.0):
        raise argparse.ArgumentTypeError(f"must be in (-90, 90) deg, got {text!r}")
    return value


def _location(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        values = [float(v) for v in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not LAT,LON[,ALT_M]: {text!r}") from None
    if len(values) not in (2, 3) or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"not LAT,LON[,ALT_M]: {text!r}")
    if not (-90.0 <= values[0] <= 90.0 and -180.0 <= values[1] <= 360.0):
        raise argparse.ArgumentTypeError(f"latitude or longitude out of range: {text!r}")
    return values[0], values[1], values[2] if len(values) == 3 else 0.0


def _iso_date(text: str) -> date:
    try:
        return date.fromisoformat(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not YYYY-MM-DD: {text!r}") from None


def _priors(args: argparse.Namespace) -> tuple[float | None, float | None]:
    """(field strength uT or None, inclination deg or None) given by --inclination or,
    from the World Magnetic Model, by --location (the field strength only when
    --field-strength is absent). Notes on stderr say where they came from."""
    inclination = args.inclination
    if args.location is None:
        if args.date is not None:
            raise _UsageError("--date needs --location")
        return None, inclination
    from magsphere.geomag import GeomagError, field_at

    lat, lon, alt = args.location
    when = args.date or datetime.now(UTC).date()
    try:
        g = field_at(lat, lon, alt, when)
    except GeomagError as exc:
        raise _UsageError(f"--location: {exc}") from None
    strength = None if args.field_strength is not None else g.intensity_ut
    if inclination is None:
        inclination = g.inclination_deg
    _err(f"note: {g.model} at {lat:g}, {lon:g} on {when.isoformat()}: inclination "
         f"{g.inclination_deg:.2f} deg, field strength {g.intensity_ut:.2f} uT"
         + ("" if args.inclination is None else "; --inclination given, used instead"))
    return strength, inclination


def _counters_text(est: OnlineCalibrator) -> str:
    st = est.status
    bad_accel = int(getattr(est, "n_bad_accel", 0))
    accel_text = f", accel unusable {bad_accel}" if bad_accel else ""
    return (
        f"used {st.samples_used}, outliers {st.outliers}, disturbed {st.disturbed}"
        f"{accel_text}; state {est.state.value}: {est.message}"
    )


def _failure_record(
    est: OnlineCalibrator, decision: Decision, field_strength: float | None
) -> dict[str, Any]:
    """Record when no calibration is in force: what the estimator knows and why."""
    st = est.status
    quality: dict[str, Any] = {"samples": int(st.samples_used), "coverage": float(st.coverage)}
    cand = est.candidate
    if cand is not None:
        q = cand.quality
        quality["fit_error"] = float(q.fit_error) if math.isfinite(q.fit_error) else None
        quality["condition"] = float(q.condition) if math.isfinite(q.condition) else None
    rec: dict[str, Any] = {
        "format": FORMAT,
        "state": est.state.value,
        "reason": est.message,
        "reason_code": est.reason.value,
        "quality": quality,
        "units": est.units,
        "created": _now_iso(),
        "software_version": __version__,
    }
    if field_strength is not None:
        rec["field_strength"] = float(field_strength)
    if decision.model is not None:
        rec["model"] = decision.model.value  # the model the last candidate was fitted with
    return rec


# ----------------------------------------------------------------- fit
def _cmd_fit(args: argparse.Namespace) -> int:
    config = _load_config(args.config)
    if args.output is not None:
        _check_output(args.output, args.file, "--output")
    if args.plot is not None:
        _check_output(args.plot, args.file, "--plot")
    wmm_strength, inclination = _priors(args)
    log, chunks = _stream_log(args)
    field_strength, units = _field_settings(args)
    if wmm_strength is not None:
        field_strength, units = wmm_strength, "uT"
    est = OnlineCalibrator(
        config, field_strength=field_strength, units=units, convention=args.convention,
        inclination_deg=inclination,
    )
    keep: list[LogChunk] = []  # what the report plots show (a bounded subsample)
    kept = 0
    progress = Progress("fit", log, args.progress)
    for chunk in chunks:
        est.update_many(chunk.raw, chunk.accel)
        if args.plot is not None or args.report is not None:
            stride = max(1, log.rows_used // _REPORT_MAX_POINTS)
            keep.append(LogChunk(chunk.t_s[::stride], chunk.raw[::stride],
                                 None if chunk.accel is None else chunk.accel[::stride]))
            kept += keep[-1].t_s.shape[0]
        progress.update()
    decision = est.finish()
    progress.close()
    _order_note(log)
    _err(f"fit: {log.rows_used} samples read from {log.source} in {progress.timing()} "
         f"({_skipped_text(log)}), {_counters_text(est)}")

    cal = est.calibration
    if cal is not None:
        record = to_record(cal, created=_now_iso(), software_version=__version__)
        code = EXIT_OK
    else:
        record = _failure_record(est, decision, field_strength)
        code = EXIT_NO_CALIBRATION
    record.update(_input_keys(log))
    if log.log_calibration is not None:
        lc = log.log_calibration
        values = ", ".join(f"{k}={v:g}" for k, v in lc["parameters"].items()) or "none logged"
        _err(f"fit: the log's own calibration ({lc['source']} instance {lc['instance']}, beside "
             f"ours in the record's 'log_calibration'): {values}")
    text = record_json(record)
    if args.output is None:
        _write_stdout(text)
    else:
        try:
            with atomic_output(args.output, (args.file,)) as fh:
                fh.write(text)
        except OutputError as exc:
            raise _UsageError(str(exc)) from None
        what = "calibration" if code == EXIT_OK else f"record (state {record['state']})"
        _err(f"fit: wrote {what} to {args.output}")
    if args.plot is not None or args.report is not None:
        accel = (np.concatenate([c.accel for c in keep])
                 if keep and all(c.accel is not None for c in keep) else None)
        sub = LogChunk(np.concatenate([c.t_s for c in keep]),
                       np.concatenate([c.raw for c in keep]), accel)
        _write_fit_report(args, log.source, sub, cal, est)
    return code


def _check_output(path: str, source: str, flag: str) -> None:
    """Refuse an output that is the input or a special file, before any work."""
    try:
        resolve_output(path, (source,), flag)
    except OutputError as exc:
        raise _UsageError(str(exc)) from None


def _write_stdout(text: str) -> None:
    """The record on stdout; a write error (full disk, closed pipe) is a clear error."""
    try:
        sys.stdout.write(text)
        sys.stdout.flush()
    except OSError as exc:
        _silence_stdout()
        if isinstance(exc, BrokenPipeError):
            raise
        raise _UsageError(
            f"cannot write the record to stdout: {exc.strerror or exc}") from None


def _silence_stdout() -> None:
    """Point fd 1 at /dev/null so the interpreter's final flush cannot fail again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):
        pass
    with contextlib.suppress(OSError, ValueError):
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - lives until exit


def _write_fit_report(args: argparse.Namespace, source: str, log: LogChunk,
                      cal: Calibration | None, est: OnlineCalibrator) -> None:
    """--plot / --report: the report plots (also without an accepted calibration)."""
    from magsphere.viz.report import write_report, write_report_dir  # matplotlib only when asked

    reason = "" if cal is not None else est.message
    kwargs = {"reason": reason, "candidate": est.candidate, "accel": log.accel,
              "title": f"magsphere fit: {os.path.basename(source)}"}
    if args.plot is not None:
        try:
            write_report(log.raw, cal, log.t_s, args.plot, **kwargs)
        except OSError as exc:
            raise _UsageError(f"--plot: cannot write {args.plot}: {exc.strerror or exc}") from None
        _err(f"fit: wrote report plot to {args.plot}")
    if args.report is not None:
        try:
            write_report_dir(args.report, log.raw, cal, log.t_s, **kwargs)
        except OSError as exc:
            raise _UsageError(
                f"--report: cannot write {args.report}: {exc.strerror or exc}"
            ) from None
        _err(f"fit: wrote report to {os.path.join(args.report, 'index.md')}")


# ----------------------------------------------------------------- replay
def _rows(chunks: Iterator[LogChunk], progress: Progress | None = None):
    """(index, t_s, (x, y, z), accel tuple or None, gyro tuple or None) for every
    usable row, streamed."""
    i = 0
    for c in chunks:
        if progress is not None:
            progress.update()
        acc = c.accel.tolist() if c.accel is not None else None
        gyr = c.gyro.tolist() if c.gyro is not None else None
        for k, (t, r) in enumerate(zip(c.t_s.tolist(), c.raw.tolist(), strict=True)):
            yield (i, t, r, (acc[k] if acc is not None else None),
                   (gyr[k] if gyr is not None else None))
            i += 1



def _open_view(path: str, source: str):
    """The Rerun view of a replay, saving to ``path`` (viz is imported only when asked)."""
    try:
        with open(path, "wb"):
            pass  # fail early, with a clear message, when the file cannot be written
    except OSError as exc:
        raise _UsageError(f"--rerun-save: cannot write {path}: {exc.strerror or exc}") from None
    from magsphere.viz.rerun_view import EstimatorView, VizSettings

    stem = os.path.splitext(os.path.basename(source))[0] or "log"
    rec_id = f"replay-{stem}-{datetime.now(UTC).strftime('%Y%m%dT%H%M%S.%fZ')}"
    return EstimatorView(recording_id=rec_id, entity_root="vehicle/replay",
                         settings=VizSettings(save=path))


def _cmd_replay(args: argparse.Namespace) -> int:
    config = _load_config(args.config)
    initial = _load_calibration(args.calibration) if args.calibration is not None else None
    inputs = (args.file,) + ((args.calibration,) if args.calibration is not None else ())
    for path, flag in ((args.output, "--output"), (args.rerun_save, "--rerun-save")):
        if path is not None:
            try:
                resolve_output(path, inputs, flag)
            except OutputError as exc:
                raise _UsageError(str(exc)) from None
    if args.rerun_save is not None and os.path.realpath(args.rerun_save) == os.path.realpath(
            args.output):
        raise _UsageError("--rerun-save and --output name the same file")
    wmm_strength, inclination = _priors(args)
    log, chunks = _stream_log(args)
    field_strength, units = _field_settings(args, initial)
    if wmm_strength is not None and (initial is None or initial.units == "raw"):
        field_strength, units = wmm_strength, "uT"
    est = OnlineCalibrator(
        config, field_strength=field_strength, units=units, convention=args.convention,
        initial=initial, inclination_deg=inclination,
    )
    if not log.has_accel and not log.has_gyro:
        _err("note: no accelerometer in the log: heading_deg assumes a level sensor")
    view = _open_view(args.rerun_save, log.source) if args.rerun_save is not None else None
    progress = Progress("replay", log, args.progress)
    try:
        with atomic_output(args.output, inputs, newline="") as out:
            code = _replay_rows(args, log, chunks, est, out, view, progress)
    except OutputError as exc:
        if view is not None:
            view.close()
            view = None
            with contextlib.suppress(OSError):
                os.remove(args.rerun_save)
        raise _UsageError(str(exc)) from None
    finally:
        progress.close()
        if view is not None:
            view.close()
    if view is not None:
        _err(f"replay: Rerun recording written to {args.rerun_save}")
    return code


def _replay_rows(args, log: LogStats, chunks: Iterator[LogChunk], est, out, view,
                 progress: Progress | None = None) -> int:
    """The replay loop: one CSV row per sample used (and the Rerun view, if any)."""
    rows = 0
    rejected = 0
    no_tilt = 0
    last_t = 0.0
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(REPLAY_COLUMNS + REPLAY_EXTRA_COLUMNS)
    cal_seen: Calibration | None = None
    fixed: list[str] = []
    model = ""
    off = mat = None
    # the service's output stage: attitude (gyro-aided when the log has gx,gy,gz),
    # the sample's own sigma and disturbance flag
    stage = HeadingOutputStage()
    for i, t_i, (x, y, z), a, g in _rows(chunks, progress):
        last_t = t_i
        try:
            ok = est.update((x, y, z), a) if a is not None else est.update((x, y, z))
        except InvalidSample as exc:
            ok = False
            if rejected == 0:
                _err(f"note: sample {i} refused by the estimator: {exc}")
        if not ok:
            rejected += 1
            continue
        cal = est.calibration
        if cal is None:
            writer.writerow((_fmt_t(t_i), est.state.value, "", "", "", "", "", "", "",
                             "", "", ""))
            rows += 1
            if view is not None:
                view.log_sample(i, t_i, (x, y, z), True, None)
                view.log_state(i, t_i, est)
            continue
        if cal is not cal_seen:
            cal_seen = cal
            off = cal.offset.tolist()
            mat = cal.body_matrix.tolist()
            fixed = [_fmt(v) for v in off]
            model = cal.model.value
            spread, _ = spread_for(cal, REPLAY_FALLBACK_CALIBRATION_SIGMA_DEG)
            stage.set_calibration(cal, spread)
        dx, dy, dz = x - off[0], y - off[1], z - off[2]
        cx = mat[0][0] * dx + mat[0][1] * dy + mat[0][2] * dz
        cy = mat[1][0] * dx + mat[1][1] * dy + mat[1][2] * dz
        cz = mat[2][0] * dx + mat[2][1] * dy + mat[2][2] * dz
        free_fall = a is not None and a[0] == 0.0 and a[1] == 0.0 and a[2] == 0.0
        out_i = stage.update(t_i, np.array((cx, cy, cz)), None if free_fall else a, g)
        heading, unc = out_i.heading_deg, out_i.uncertainty_deg
        if free_fall and g is None:  # zero specific force: the tilt is undefined
            heading = unc = None
            no_tilt += 1
        writer.writerow([_fmt_t(t_i), est.state.value, _fmt(heading), _fmt(cx),
                         _fmt(cy), _fmt(cz), *fixed, _fmt(unc), model,
                         "1" if out_i.disturbed else "0"])
        rows += 1
        if view is not None:
            view.log_sample(i, t_i, (x, y, z), view.gate(est, (x, y, z)),
                            (cx, cy, cz), heading_deg=heading)
            view.log_state(i, t_i, est)
    est.finish()
    if progress is not None:
        progress.close()
    _order_note(log)
    if view is not None and log.rows_used:
        view.log_state(log.rows_used - 1, last_t, est, force=True)
    extra = ""
    if rejected:
        extra += f", {rejected} refused by the estimator (no row)"
    if no_tilt:
        extra += f", {no_tilt} rows without heading (zero accelerometer reading)"
    timing = f" in {progress.timing()}" if progress is not None else ""
    _err(f"replay: {log.rows_used} samples read from {log.source}{timing} "
         f"({_skipped_text(log)}), {rows} rows written to {args.output}{extra}")
    _err(f"replay: at end of log: {_counters_text(est)}")
    return EXIT_OK if est.calibration is not None else EXIT_NO_CALIBRATION


# ----------------------------------------------------------------- export
#: --format of ``export``: (writer key, what the file is).
EXPORT_FORMATS = {
    "ardupilot": "ArduPilot .parm (COMPASS_OFS*, DIA*, ODI*, SCALE*)",
    "px4": "PX4 QGroundControl .params (CAL_MAG{n}_*)",
    "ros": "ROS 2 parameter YAML (tesla, REP 103 FLU)",
    "json": "the validated calibration record",
}


def _export_text(args: argparse.Namespace, cal: Calibration, rec: dict[str, Any]) -> str:
    """The export file's text; ExportError when the target cannot hold the record."""
    from magsphere import export_text, exports

    if args.format in ("ros", "json") and args.instance is not None:
        raise _UsageError(f"--instance applies to ardupilot and px4 only, not {args.format}")
    if args.format == "json":
        return record_json(rec)
    header = [
        f"magsphere {__version__}: {EXPORT_FORMATS[args.format]}",
        f"from {os.path.basename(args.file)} (created {rec.get('created') or 'unknown'}, "
        f"model {rec.get('model', 'ellipsoid')}, convention {cal.convention})",
        f"exported {_now_iso()}",
    ]
    instance = 0 if args.instance is None else args.instance
    if args.format == "ardupilot":
        params = exports.ardupilot(cal, instance, args.raw_units)
        text = export_text.ardupilot_parm(params, header)
    elif args.format == "px4":
        params = exports.px4(cal, instance, args.raw_units)
        header.append(f"set CAL_MAG{instance}_ID to the device id of the magnetometer "
                      "(PX4 applies a calibration only to the device it names)")
        text = export_text.qgc_params(params, header)
    else:
        ros = exports.ros(cal, args.raw_units)
        notes = () if cal.alignment is None else (
            "calibration.alignment rotates the corrected field into the body frame (FLU)",)
        params = exports.ParameterSet("ros", (), notes)
        text = export_text.ros_yaml(ros, header, notes, extra={
            "created": str(rec.get("created") or ""), "software_version": __version__})
    for note in params.notes:
        _err(f"note: {note}")
    return text


def _cmd_export(args: argparse.Namespace) -> int:
    from magsphere.exports import ExportError

    cal = _load_calibration(args.file, "CAL.json")
    with open(args.file, encoding="utf-8") as fh:  # readable: _load_calibration read it
        rec = json.load(fh)
    try:
        text = _export_text(args, cal, rec)
    except ExportError as exc:
        raise _UsageError(f"{args.format} cannot represent {args.file}: {exc}") from None
    if args.output is None:
        _write_stdout(text)
        return EXIT_OK
    try:  # as fit's --output: never over the input, never a torn file
        with atomic_output(args.output, (args.file,)) as fh:
            fh.write(text)
    except OutputError as exc:
        raise _UsageError(str(exc)) from None
    _err(f"export: wrote {args.format} parameters to {args.output}")
    return EXIT_OK


# ----------------------------------------------------------------- parser
def _add_estimator_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--field-strength", type=_positive_float, metavar="F",
        help="expected |field| after correction, in uT; without it the calibration is in "
             "raw units ('raw')",
    )
    p.add_argument(
        "--inclination", type=_inclination, metavar="DEG",
        help="the field's inclination (dip below the horizontal, deg, positive down): "
             "a level drive's vertical offset, which the data alone do not determine, is "
             "then set by the dip (without it, or --location, such a fit is refused with "
             "reason 'not observable')",
    )
    p.add_argument(
        "--location", type=_location, metavar="LAT,LON[,ALT_M]",
        help="where the log was recorded (geodetic deg, altitude m above the WGS 84 "
             "ellipsoid): the World Magnetic Model's inclination is used as above, and "
             "its field strength when --field-strength is not given (needs wmm-calculator, "
             "in the zenoh extra)",
    )
    p.add_argument(
        "--date", type=_iso_date, metavar="YYYY-MM-DD",
        help="with --location: the date of the log (default today)",
    )
    p.add_argument(
        "--convention", choices=("symmetric", "seed"), default="symmetric",
        help="matrix convention: symmetric square root (default) or the paper's K^-1",
    )
    p.add_argument(
        "--config", metavar="CONFIG.toml",
        help="TOML file whose [estimator] table sets EstimatorConfig fields "
             "(see configs/estimator.toml)",
    )


def _nonneg_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return value


def _add_reader_options(p: argparse.ArgumentParser) -> None:
    """The log options of fit and replay (CONVENTIONS.md, "Readers"; docs/readers.md)."""
    g = p.add_argument_group("reading the log (docs/readers.md)")
    exts = sorted(e.lstrip(".") for exts, _, _ in FORMATS.values() for e in exts)
    g.add_argument("--format", metavar="FMT",
                   help=f"log format: {', '.join(sorted(FORMATS))} or an extension "
                        f"({', '.join(exts)}); default: by the file's extension (else CSV)")
    g.add_argument("--instance", type=_nonneg_int, default=0, metavar="N",
                   help="compass / sensor instance in ArduPilot, PX4 and CAN logs (default 0)")
    g.add_argument("--topic", metavar="NAME",
                   help="ROS 2 bags: the sensor_msgs/msg/MagneticField topic (default: the "
                        "only one); PX4: the topic to read the field from")
    g.add_argument("--columns", metavar="ROLE=NAME,...",
                   help="CSV: header names of the roles t,mx,my,mz[,ax,ay,az][,gx,gy,gz], "
                        "e.g. t=time,mx=mag_x,my=mag_y,mz=mag_z")
    g.add_argument("--units", metavar="U",
                   help=f"unit of the magnetometer values in the log ({', '.join(MAG_UNITS)}, "
                        "or counts with --scale); they are converted to uT. Default: what the "
                        "log format says; a CSV without it is taken as it is ('raw')")
    g.add_argument("--scale", type=_positive_float, metavar="UT_PER_COUNT",
                   help="with --units counts: micro-tesla per count")
    g.add_argument("--accel-units", choices=("g", "m/s2"),
                   help="unit of the accelerometer (default: detected from |a|, about 1 in g "
                        "or 9.8 in m/s^2)")
    g.add_argument("--mount", metavar="SPEC",
                   help="sensor-to-body axes: the sensor axis of body x,y,z (FRD), e.g. "
                        "x,-y,-z, or nine numbers (rows of the rotation)")
    g.add_argument("--progress", choices=("auto", "always", "never"), default="auto",
                   help="progress on stderr: a bar on a terminal (auto, default), lines "
                        "(always), or none")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``magsphere`` (subcommands fit, replay, run, simulate)."""
    parser = argparse.ArgumentParser(
        prog="magsphere",
        description="Online three-axis magnetometer calibration.",
        epilog="exit codes: 0 calibration accepted, 3 no acceptable calibration, "
               "2 unreadable input or bad arguments",
    )
    parser.add_argument("--version", action="version", version=f"magsphere {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    fit = sub.add_parser(
        "fit", help="calibration record of a whole log",
        description="Fit a calibration to a whole log (CSV: t or t_s, mx,my,mz[,ax,ay,az]) and "
                    "print its record as JSON (or write it with --output). Exit 0 when "
                    "accepted, 3 when no acceptable fit exists (the record says why in "
                    "'reason'), 2 on unreadable input.",
    )
    fit.add_argument("file", metavar="FILE",
                     help="log file: CSV, ArduPilot .bin, PX4 .ulg, ROS 2 .mcap/.db3, CAN "
                          ".log/.asc/.blf")
    fit.add_argument("--output", "-o", metavar="CAL.json",
                     help="write the record to this file instead of stdout")
    fit.add_argument("--plot", metavar="FILE.png",
                     help="write a report plot: raw and corrected points, |m| before and "
                          "after, sphere coverage, the parameters (also when no fit is accepted)")
    fit.add_argument("--report", metavar="DIR",
                     help="write the report as several PNGs and an index.md into DIR")
    _add_estimator_options(fit)
    _add_reader_options(fit)
    fit.set_defaults(handler=_cmd_fit)

    replay = sub.add_parser(
        "replay", help="every sample through the online estimator, one CSV row each",
        description="Run every sample of a log through the online estimator in order and "
                    "write one row per sample used: "
                    + ",".join(REPLAY_COLUMNS + REPLAY_EXTRA_COLUMNS)
                    + ". heading_deg and cx,cy,cz stay empty until a calibration is in force. "
                    "Exit 0 when a calibration is in force at the end, 3 when not, 2 on "
                    "unreadable input.",
    )
    replay.add_argument("file", metavar="FILE",
                        help="log file: CSV, ArduPilot .bin, PX4 .ulg, ROS 2 .mcap/.db3, "
                             "CAN .log/.asc/.blf")
    replay.add_argument("--output", "-o", metavar="OUT.csv", required=True,
                        help="the CSV to write")
    replay.add_argument("--calibration", metavar="CAL.json",
                        help="start from this calibration record (warm start)")
    replay.add_argument("--rerun-save", metavar="X.rrd",
                        help="also write a Rerun recording of the run (raw and corrected "
                             "points, the fitted ellipsoid, parameters and quality over time, "
                             "state changes); open it with `rerun X.rrd`")
    _add_estimator_options(replay)
    _add_reader_options(replay)
    replay.set_defaults(handler=_cmd_replay)

    export = sub.add_parser(
        "export", help="the calibration as an autopilot's parameter file",
        description="Write a calibration record in a target's own terms: "
                    + "; ".join(f"{k}: {v}" for k, v in EXPORT_FORMATS.items())
                    + ". Conventions and formulas: docs/exports.md. Exit 2 with the reason "
                    "when the target cannot represent the record.",
    )
    export.add_argument("file", metavar="CAL.json", help="calibration record (state accepted)")
    export.add_argument("--format", required=True, choices=tuple(EXPORT_FORMATS),
                        help="target")
    export.add_argument("--instance", type=int, metavar="N",
                        help="compass instance on the autopilot (default 0; ArduPilot 0..2 "
                             "= COMPASS_OFS, OFS2, OFS3; PX4 0..3 = CAL_MAG0..3)")
    export.add_argument("--output", "-o", metavar="FILE",
                        help="write the file here instead of stdout")
    export.add_argument("--raw-units", metavar="U",
                        help="unit of the record's raw samples and offset (T, mT, uT, nT, G, "
                             "mG) when the record does not say it in 'raw_units'")
    export.set_defaults(handler=_cmd_export)

    demo.add_parser(sub)

    run.add_parser(sub)
    simulate.add_parser(sub)
    return parser


def _require_extras(args: argparse.Namespace) -> None:
    """Stop at once, with one line, when the command needs an extra that is missing.

    ``run`` checks its transport's extra itself, once its settings are read.
    """
    cmd = args.command
    if cmd in ("fit", "replay") and getattr(args, "location", None) is not None:
        require(f"magsphere {cmd} --location", "zenoh", ("wmm",))
    if cmd == "fit" and (args.plot is not None or args.report is not None):
        require("magsphere fit --plot/--report", "viz", ("matplotlib",))
    elif cmd == "replay" and args.rerun_save is not None:
        require("magsphere replay --rerun-save", "viz", ("rerun",))
    elif cmd == "demo" and not args.offline:
        require("magsphere demo", "zenoh")
    elif cmd == "simulate":
        if args.can_log:
            require("magsphere simulate --can-log", "can")
        else:
            require("magsphere simulate", "zenoh")


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (0, 2 or 3)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2)
        return exc.code if isinstance(exc.code, int) else EXIT_ERROR
    try:
        _require_extras(args)
        return args.handler(args)
    except _UsageError as exc:
        _err(f"magsphere {args.command}: {exc}")
        return EXIT_ERROR
    except MissingExtra as exc:
        _err(str(exc))
        return EXIT_ERROR
    except ModuleNotFoundError as exc:  # an optional library a deeper import needed
        extra = extra_for(exc.name)
        if extra is None:
            raise
        _err(str(MissingExtra(f"magsphere {args.command}", extra, exc.name or "")))
        return EXIT_ERROR
    except BrokenPipeError:
        # stdout closed early (e.g. piped into head): nothing more to say
        try:
            sys.stdout = open(os.devnull, "w")  # silence the flush at exit
        except OSError:
            pass
        return EXIT_ERROR


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["EXIT_ERROR", "EXIT_NO_CALIBRATION", "EXIT_OK", "REPLAY_COLUMNS", "build_parser",
           "main"]
