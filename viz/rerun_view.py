"""Watch the online calibration converge in Rerun, live or from a recording.

:class:`EstimatorView` takes the samples as they arrive and, after each of the
estimator's evaluations (at most ``ellipsoid_rate_hz`` of sample time), its
state, and logs them to an explicit :class:`rerun.RecordingStream` (never the
global one). Entities, under ``<root>`` (default ``vehicle/<recording id>``):

``<root>/mag/raw``            Points3D, every ``point_decimation``-th raw sample; grey:
                              used, no calibration in force yet; green: within the
                              gate of the calibration in force; red: outlier.
``<root>/mag/corrected``      Points3D, the same samples corrected with the calibration
                              in force (field units; absent until one is in force).
``<root>/mag/fit``            Ellipsoids3D, the current fit (the estimator's candidate,
                              else the calibration in force, else its running
                              least-squares estimate): centre = offset, half sizes and
                              rotation from the eigenvectors of the shape; yellow
                              converging, green accepted, red rejected, grey collecting.
``<root>/mag/offset``         Arrows3D from the origin to the accepted offset.
``<root>/plots/offset/x``, ``/y``, ``/z``  Scalars, the fit's centre (raw units), one
                              entity (and panel) per axis: offsets of 6194 and 250 do not
                              share a scale.
``<root>/plots/seed/gain``    Scalars kx, ky, kz (raw units per field unit).
``<root>/plots/seed/angle_deg``  Scalars alpha, beta, gamma (deg).
``<root>/plots/quality/fit_error``, ``.../coverage``, ``.../heading_uncertainty_deg``
``<root>/plots/field/raw_norm``, ``<root>/plots/field/corrected_norm``
                              |m| before and after the calibration (the paper's Fig. 3).
``<root>/plots/heading/magnetic_deg``  magnetic heading of the corrected samples.
``<root>/log``                TextLog: every change of state or reason (not per sample).
``<root>/key``                TextDocument (static): the colour key of the 3-D view.

Each time-series panel holds series of one unit and scale (offset per axis;
gains; angles; fit error; coverage; heading uncertainty; |m| raw; |m| corrected;
heading), since a shared axis flattens the small series into a line.

Timelines: ``sample`` (sequence, the caller's sample number) and ``t``
(duration, the sample time in seconds); each timeline keeps one kind.

The per-sample data is buffered and sent as columns (``send_columns``) every
0.25 s of wall time (or 4096 rows) and on :meth:`EstimatorView.close`: the cloud
accumulates without re-logging it, since the blueprint gives the point entities
a visible time range from the start to the time cursor (the ellipsoid and the
arrow stay latest-at).

This is the only module of the project that imports ``rerun``.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from magsphere.online.estimator import OnlineCalibrator
from magsphere.online.types import Calibration, Ellipsoid, EstimatorState, FitModel, Reason
from scipy.spatial.transform import Rotation

from .settings import VizSettings

__all__ = [
    "EstimatorView",
    "VizSettings",
    "ellipsoid_pose",
    "gate_passes",
    "rerun_cli_path",
]

SPAWN_PORT = 9876
#: send the buffered per-sample rows when this many are waiting, or after this wall time
#: (a chunk per send: sending each few rows would make the file mostly chunk overhead)
_MAX_BUFFERED_ROWS = 4096
_SEND_INTERVAL_S = 0.25

_GREY = (160, 160, 160)
_GREEN = (40, 200, 80)
_RED = (230, 40, 40)
_YELLOW = (240, 200, 0)
_BLUE = (60, 140, 255)
_STATE_COLOURS = {
    EstimatorState.COLLECTING: _GREY,
    EstimatorState.CONVERGING: _YELLOW,
    EstimatorState.ACCEPTED: _GREEN,
    EstimatorState.REJECTED: _RED,
}
_WARN_REASONS = (
    Reason.NOT_POSITIVE_DEFINITE, Reason.RADIUS_NOT_POSITIVE, Reason.FIT_ERROR_TOO_HIGH,
    Reason.NOT_FINITE, Reason.FIELD_CHANGED,
)

def _hex(rgb: tuple[int, int, int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*rgb)


#: The 3-D view's colour key (a Rerun 3-D view has no legend of its own).
COLOUR_KEY = f"""\
**3-D view colours**

| colour | points (`mag/raw`, `mag/corrected`) |
|---|---|
| grey `{_hex(_GREY)}` | raw sample used, no calibration in force yet |
| green `{_hex(_GREEN)}` | raw sample within the gate of the calibration in force |
| red `{_hex(_RED)}` (large) | outlier: refused by the estimator |
| blue `{_hex(_BLUE)}` | corrected sample (field units; on the sphere of radius F) |

| colour | ellipsoid `mag/fit` (the current fit) |
|---|---|
| grey | collecting (running estimate) |
| yellow `{_hex(_YELLOW)}` | converging |
| green | accepted |
| red | rejected |

Green arrow `mag/offset`: from the origin to the accepted offset (raw units).
"""

_POINT_RADIUS = rr.Radius.ui_points(2.5)
_OUTLIER_RADIUS = rr.Radius.ui_points(4.0)


def rerun_cli_path() -> str | None:
    """Path of the native ``rerun`` binary shipped with rerun-sdk (else on PATH), or None."""
    try:
        import rerun_cli  # the wheel's binary package
    except ImportError:
        rerun_cli = None
    if rerun_cli is not None and rerun_cli.__file__ is not None:
        exe = Path(rerun_cli.__file__).with_name("rerun" + (".exe" if os.name == "nt" else ""))
        if exe.is_file():
            return str(exe)
    beside = Path(sys.executable).with_name("rerun")
    if beside.is_file():
        return str(beside)
    return shutil.which("rerun")


def ellipsoid_pose(e: Ellipsoid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centre (3,), half sizes (3,), quaternion xyzw (4,)) of an ellipsoid.

    The eigenvectors of ``shape`` (columns of V, eigenvalues 1/semi-axis^2) are the
    principal axes; V is made a proper rotation (det +1) before conversion, since
    ``eigh`` may return a reflection.
    """
    w, v = np.linalg.eigh(e.shape)
    if np.linalg.det(v) < 0:
        v[:, 0] = -v[:, 0]
    half = 1.0 / np.sqrt(w)
    quat = Rotation.from_matrix(v).as_quat()  # scalar last = rerun's xyzw
    return np.asarray(e.center, dtype=float), half, quat


class _Gate:
    """The outlier gate of one calibration, as plain floats (cheap per sample)."""

    __slots__ = ("cal", "off", "w", "lo2", "hi2")

    def __init__(self, est: OnlineCalibrator, cal: Calibration) -> None:
        cfg = est.config
        gate = cfg.outlier_gate
        if cal.model is FitModel.ELLIPSOID and math.isfinite(cal.quality.fit_error):
            gate = min(max(cfg.outlier_sigmas * cal.quality.fit_error, cfg.outlier_gate_min),
                       cfg.outlier_gate)
        self.cal = cal
        self.off = [float(v) for v in cal.offset]
        self.w = (cal.matrix / cal.field_strength).tolist()
        self.lo2 = max(1.0 - gate, 0.0) ** 2
        self.hi2 = (1.0 + gate) ** 2

    def passes(self, raw: Sequence[float]) -> bool:
        x, y, z = raw
        dx, dy, dz = x - self.off[0], y - self.off[1], z - self.off[2]
        w0, w1, w2 = self.w
        u = w0[0] * dx + w0[1] * dy + w0[2] * dz
        v = w1[0] * dx + w1[1] * dy + w1[2] * dz
        s = w2[0] * dx + w2[1] * dy + w2[2] * dz
        m2 = u * u + v * v + s * s
        return self.lo2 <= m2 <= self.hi2


def gate_passes(est: OnlineCalibrator, raw: Sequence[float]) -> bool:
    """Whether a raw sample is within the outlier gate of the calibration in force.

    The colour of a raw point. It follows the estimator's gate (a multiple of the
    fit error for a full ellipsoid model, ``outlier_gate`` otherwise); the
    estimator's own decision also looks at a window of later samples (disturbance)
    and is not available per sample, so this is the display's approximation.
    True when no calibration is in force. :meth:`EstimatorView.gate` is the same,
    cached per calibration.
    """
    cal = est.calibration
    return True if cal is None else _Gate(est, cal).passes(raw)


def _entity_part(text: str) -> str:
    """A safe entity-path part: letters, digits, '_' and '-' kept, the rest '_'."""
    return re.sub(r"[^A-Za-z0-9_\-]", "_", text) or "_"


def _finite(*values: float | None) -> bool:
    return all(v is not None and math.isfinite(v) for v in values)


class _Rows:
    """Buffered per-sample rows of one entity: times plus values."""

    __slots__ = ("seq", "t", "values", "colors", "radii")

    def __init__(self) -> None:
        self.seq: list[int] = []
        self.t: list[float] = []
        self.values: list = []
        self.colors: list = []
        self.radii: list[float] = []

    def __len__(self) -> int:
        return len(self.seq)

    def clear(self) -> None:
        self.seq.clear()
        self.t.clear()
        self.values.clear()
        self.colors.clear()
        self.radii.clear()


class EstimatorView:
    """Streams an :class:`~online.estimator.OnlineCalibrator` run to Rerun.

    Parameters
    ----------
    app_id : Rerun application id.
    recording_id : id of this recording (one per run, vehicle or session).
    entity_root : entity path all data goes under; default ``vehicle/<recording_id>``.
    settings : the sinks and rates; with no sink chosen the view is disabled and
        every method returns at once (nothing is buffered).

    Use :meth:`log_sample` for every sample and :meth:`log_state` after it (it is
    cheap between ticks), then :meth:`close` (flushes and writes the file footer).
    The view is also a context manager.
    """

    def __init__(
        self,
        app_id: str = "magsphere",
        *,
        recording_id: str,
        entity_root: str | None = None,
        settings: VizSettings | None = None,
    ) -> None:
        self.settings = settings if settings is not None else VizSettings()
        self.recording_id = str(recording_id)
        if entity_root is None:
            entity_root = f"vehicle/{_entity_part(self.recording_id)}"
        self.root = "/" + "/".join(_entity_part(p) for p in entity_root.strip("/").split("/"))
        self.enabled = self.settings.enabled
        self._closed = False
        self._strict = True if self.settings.strict else None
        self._decimation = self.settings.point_decimation
        self._min_dt = 1.0 / self.settings.ellipsoid_rate_hz
        self._n_samples = 0
        self._last_state_t = -math.inf
        self._last_evals: int | None = None
        self._last_state: tuple[EstimatorState, Reason] | None = None
        self._last_fit: object | None = None
        self._last_shown: Calibration | None = None
        self._last_cal: Calibration | None = None
        self._gate: _Gate | None = None
        self._raw = _Rows()
        self._corrected = _Rows()
        self._raw_norm = _Rows()
        self._corr_norm = _Rows()
        self._heading = _Rows()
        self._last_send = time.monotonic()
        self.viewer_process: subprocess.Popen | None = None
        self.rec: rr.RecordingStream | None = None
        if not self.enabled:
            return
        self.blueprint = self.make_blueprint()
        self.rec = rr.RecordingStream(app_id, recording_id=self.recording_id)
        self.rec.set_sinks(*self._make_sinks(), default_blueprint=self.blueprint)
        self._log_static()

    # ------------------------------------------------------------ setup
    def _make_sinks(self) -> list:
        s = self.settings
        sinks: list = []
        if s.save:
            sinks.append(rr.FileSink(os.fspath(s.save)))
        if s.serve_grpc_port:
            # loopback only (rr.serve_grpc binds 0.0.0.0)
            sinks.append(rr.GrpcServerSink(bind_ip="127.0.0.1", port=s.serve_grpc_port))
        if s.connect:
            sinks.append(rr.GrpcSink(s.connect))
        if s.spawn:
            self.viewer_process = self._spawn_viewer()
            sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{SPAWN_PORT}/proxy"))
        return sinks

    @staticmethod
    def _spawn_viewer() -> subprocess.Popen:
        """Start the native viewer listening on 127.0.0.1 only (rr.spawn binds 0.0.0.0)."""
        exe = rerun_cli_path()
        if exe is None:
            raise RuntimeError("spawn: no rerun binary found (rerun-sdk's rerun_cli, or on PATH)")
        env = dict(os.environ, RERUN_APP_ONLY="true")
        return subprocess.Popen(
            [exe, "--bind", "127.0.0.1", "--port", str(SPAWN_PORT)],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            env=env, start_new_session=True,
        )

    def make_blueprint(self) -> rrb.Blueprint:
        """3D view of ``<root>/mag`` with its colour key and the text log, beside time
        series panels of one scale each (offset per axis, gains, angles, fit error,
        coverage, heading uncertainty, |m| raw, |m| corrected, heading)."""
        r = self.root
        # from the start up to the time cursor, on both timelines
        history = [
            rrb.VisibleTimeRange("sample", start=rrb.TimeRangeBoundary.infinite(),
                                 end=rrb.TimeRangeBoundary.cursor_relative(seq=0)),
            rrb.VisibleTimeRange("t", start=rrb.TimeRangeBoundary.infinite(),
                                 end=rrb.TimeRangeBoundary.cursor_relative(seconds=0.0)),
        ]
        accumulate = rrb.VisibleTimeRanges(history)
        view3d = rrb.Spatial3DView(
            origin=f"{r}/mag", name="Magnetometer (raw, corrected, fit)",
            # the cloud accumulates; the ellipsoid and arrow stay latest-at
            overrides={f"{r}/mag/raw": accumulate, f"{r}/mag/corrected": accumulate},
        )
        # the time axes show the whole history (their default is a window near the cursor)
        axis = rrb.TimeAxis(view_range=rr.TimeRange(
            start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative()))
        def panel(sub: str, name: str) -> rrb.TimeSeriesView:
            return rrb.TimeSeriesView(origin=f"{r}/plots/{sub}", name=name, axis_x=axis)

        plots = rrb.Vertical(
            rrb.Horizontal(*(panel(f"offset/{a}", f"Offset {a} (raw units)") for a in "xyz")),
            rrb.Horizontal(panel("seed/gain", "Gains kx ky kz (raw per field unit)"),
                           panel("seed/angle_deg", "Angles alpha beta gamma (deg)")),
            rrb.Horizontal(panel("quality/fit_error", "Fit error (fraction of F)"),
                           panel("quality/coverage", "Coverage (0-1)"),
                           panel("quality/heading_uncertainty_deg",
                                 "Heading uncertainty (deg)")),
            rrb.Horizontal(panel("field/raw_norm", "|m| raw (raw units)"),
                           panel("field/corrected_norm", "|m| corrected (field units)")),
            panel("heading", "Magnetic heading (deg)"),
        )
        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(view3d,
                             rrb.Horizontal(
                                 rrb.TextDocumentView(origin=f"{r}/key", name="Colour key"),
                                 rrb.TextLogView(origin=f"{r}/log", name="Estimator log"),
                                 column_shares=[1, 2]),
                             row_shares=[3, 1]),
                plots,
                column_shares=[3, 2],
            ),
            rrb.TimePanel(timeline="sample", play_state="following"),
            collapse_panels=True,
        )

    def _log(self, path: str, entity, *, static: bool = False) -> None:
        self.rec.log(self.root + path, entity, static=static, strict=self._strict)

    def _log_static(self) -> None:
        self._log("/key", rr.TextDocument(COLOUR_KEY, media_type=rr.MediaType.MARKDOWN),
                  static=True)
        series = {
            "/plots/offset/x": (["offset x"], [_RED]),
            "/plots/offset/y": (["offset y"], [_GREEN]),
            "/plots/offset/z": (["offset z"], [_BLUE]),
            "/plots/seed/gain": (["kx", "ky", "kz"], [_RED, _GREEN, _BLUE]),
            "/plots/seed/angle_deg": (["alpha", "beta", "gamma"], [(255, 120, 0), (0, 180, 180),
                                                                   (180, 0, 220)]),
            "/plots/quality/fit_error": (["fit error"], [_RED]),
            "/plots/quality/coverage": (["coverage"], [_BLUE]),
            "/plots/quality/heading_uncertainty_deg": (["heading uncertainty (deg)"], [_YELLOW]),
            "/plots/field/raw_norm": (["|m| raw"], [_GREY]),
            "/plots/field/corrected_norm": (["|m| corrected"], [_GREEN]),
            "/plots/heading/magnetic_deg": (["magnetic heading"], [_BLUE]),
        }
        for path, (names, colours) in series.items():
            self._log(path, rr.SeriesLines(names=names, colors=colours), static=True)

    # ------------------------------------------------------------ input
    def gate(self, estimator: OnlineCalibrator, raw: Sequence[float]) -> bool:
        """:func:`gate_passes`, cached for the calibration in force (a few µs less)."""
        cal = estimator.calibration
        if cal is None:
            return True
        g = self._gate
        if g is None or g.cal is not cal:
            g = self._gate = _Gate(estimator, cal)
        return g.passes(raw)

    def log_sample(
        self,
        seq: int,
        t_s: float,
        raw: Sequence[float],
        used: bool,
        corrected: Sequence[float] | None = None,
        *,
        heading_deg: float | None = None,
    ) -> None:
        """One sample: raw (3,) raw units; ``used`` False for a refused sample (red);
        ``corrected`` (3,) with the calibration in force, or None; the magnetic heading.

        Only every ``point_decimation``-th sample is kept (refused ones always).
        """
        if not self.enabled or self._closed:
            return
        n = self._n_samples
        self._n_samples = n + 1
        if used and n % self._decimation:
            return
        seq = int(seq)
        t = float(t_s)
        x, y, z = (float(v) for v in raw)
        if not _finite(x, y, z, t):
            return
        colour = (_GREEN if corrected is not None else _GREY) if used else _RED
        rows = self._raw
        rows.seq.append(seq)
        rows.t.append(t)
        rows.values.append((x, y, z))
        rows.colors.append(colour)
        rows.radii.append(_POINT_RADIUS if used else _OUTLIER_RADIUS)
        norm = self._raw_norm
        norm.seq.append(seq)
        norm.t.append(t)
        norm.values.append(math.sqrt(x * x + y * y + z * z))
        if corrected is not None:
            cx, cy, cz = (float(v) for v in corrected)
            if _finite(cx, cy, cz):
                rows = self._corrected
                rows.seq.append(seq)
                rows.t.append(t)
                rows.values.append((cx, cy, cz))
                rows.colors.append(_BLUE if used else _RED)
                rows.radii.append(_POINT_RADIUS if used else _OUTLIER_RADIUS)
                if used:
                    norm = self._corr_norm
                    norm.seq.append(seq)
                    norm.t.append(t)
                    norm.values.append(math.sqrt(cx * cx + cy * cy + cz * cz))
        if heading_deg is not None and used and math.isfinite(heading_deg):
            h = self._heading
            h.seq.append(seq)
            h.t.append(t)
            h.values.append(float(heading_deg))
        if (len(self._raw) >= _MAX_BUFFERED_ROWS
                or time.monotonic() - self._last_send >= _SEND_INTERVAL_S):
            self._send_rows()

    def log_state(
        self, seq: int, t_s: float, estimator: OnlineCalibrator, *, force: bool = False
    ) -> None:
        """The estimator after sample ``seq`` at ``t_s`` (s); call it after every sample.

        A change of state or reason goes to the text log at once. The ellipsoid,
        the offset arrow and the time series are logged after an evaluation of the
        estimator (their values change only then), at most every
        1/``ellipsoid_rate_hz`` s of sample time; ``force``: now (after ``finish()``).

        Nothing here changes the estimator: its running estimate is read only
        right after an evaluation, when its input buffer is empty, so a replay
        gives the same numbers with and without a view.
        """
        if not self.enabled or self._closed:
            return
        est = estimator
        key = (est.state, est.reason)
        changed = key != self._last_state
        # an evaluation happened in the update just before this call
        evaluated = self._last_evals is not None and est.n_evaluations != self._last_evals
        self._last_evals = est.n_evaluations
        if not (changed or evaluated or force):
            return
        t = float(t_s)
        if not math.isfinite(t):
            return
        rec = self.rec
        rec.set_time("sample", sequence=int(seq))
        rec.set_time("t", duration=t)
        if changed:
            self._log_change(est)
            self._last_state = key
        if not (force or (evaluated and (t - self._last_state_t >= self._min_dt
                                         or t < self._last_state_t))):
            return
        self._last_state_t = t
        self._log_fit(est, just_evaluated=evaluated or force)
        self._log_calibration(est)

    def _log_change(self, est: OnlineCalibrator) -> None:
        st = est.status
        level = (
            rr.TextLogLevel.WARN if (est.state is EstimatorState.REJECTED
                                     or est.reason in _WARN_REASONS)
            else rr.TextLogLevel.INFO
        )
        text = (f"{est.state.value} ({est.reason.value}): {est.message} "
                f"[used {st.samples_used}, outliers {st.outliers}, disturbed {st.disturbed}]")
        self._log("/log", rr.TextLog(text, level=level))

    def _log_fit(self, est: OnlineCalibrator, *, just_evaluated: bool) -> None:
        shown = est.candidate if est.candidate is not None else est.calibration
        if shown is not None:
            e = shown.ellipsoid
        elif just_evaluated:
            e = est.estimate()  # its input buffer was just emptied by the evaluation
        else:
            e = None
        colour = _STATE_COLOURS.get(est.state, _GREY)
        fit_key = (id(shown) if shown is not None else None, est.state,
                   None if e is None else tuple(e.center))
        centre = None
        if e is not None:
            try:
                centre, half, quat = ellipsoid_pose(e)
            except (np.linalg.LinAlgError, ValueError):
                centre = None
            if centre is not None and not (np.all(np.isfinite(half))
                                           and np.all(np.isfinite(centre))):
                centre = None
        if centre is not None and fit_key != self._last_fit:
            label = est.state.value + (f" {shown.model.value}" if shown is not None
                                       else " (running estimate)")
            self._log("/mag/fit", rr.Ellipsoids3D(
                centers=[centre], half_sizes=[half], quaternions=[quat], colors=[colour],
                fill_mode="MajorWireframe", labels=[label],
            ))
            self._last_fit = fit_key
        # the time series get a row at every logged evaluation (lines reach the present)
        if centre is not None:
            for axis_name, value in zip("xyz", centre, strict=True):
                self._log(f"/plots/offset/{axis_name}", rr.Scalars([float(value)]))
        self._log("/plots/quality/coverage", rr.Scalars([float(est.last_coverage)]))
        if shown is None:
            return
        self._last_shown = shown
        sm = shown.seed_model
        gains = (sm.kx, sm.ky, sm.kz)
        angles = (sm.alpha_deg, sm.beta_deg, sm.gamma_deg)
        if _finite(*gains):
            self._log("/plots/seed/gain", rr.Scalars(gains))
        if _finite(*angles):
            self._log("/plots/seed/angle_deg", rr.Scalars(angles))
        if _finite(shown.quality.fit_error):
            self._log("/plots/quality/fit_error", rr.Scalars([shown.quality.fit_error]))
        if _finite(shown.heading_uncertainty_deg):
            self._log("/plots/quality/heading_uncertainty_deg",
                      rr.Scalars([shown.heading_uncertainty_deg]))

    def _log_calibration(self, est: OnlineCalibrator) -> None:
        cal = est.calibration
        if cal is None or cal is self._last_cal:
            return
        self._last_cal = cal
        self._log("/mag/offset", rr.Arrows3D(
            origins=[[0.0, 0.0, 0.0]], vectors=[cal.offset], colors=[_GREEN],
            labels=[f"offset ({cal.model.value})"],
        ))

    def _send_rows(self) -> None:
        """Send the buffered per-sample rows as columns (one row per sample)."""
        self._last_send = time.monotonic()
        rec = self.rec
        for path, rows in (("/mag/raw", self._raw), ("/mag/corrected", self._corrected)):
            n = len(rows)
            if not n:
                continue
            cols = rr.Points3D.columns(
                positions=np.asarray(rows.values, dtype=float),
                colors=np.asarray(rows.colors, dtype=np.uint8),
                radii=np.asarray(rows.radii, dtype=np.float32),
            ).partition(np.ones(n, dtype=np.int64))
            rec.send_columns(self.root + path, indexes=self._index(rows), columns=cols,
                             strict=self._strict)
            rows.clear()
        for path, rows in (("/plots/field/raw_norm", self._raw_norm),
                           ("/plots/field/corrected_norm", self._corr_norm),
                           ("/plots/heading/magnetic_deg", self._heading)):
            if not len(rows):
                continue
            rec.send_columns(self.root + path, indexes=self._index(rows),
                             columns=rr.Scalars.columns(scalars=np.asarray(rows.values)),
                             strict=self._strict)
            rows.clear()

    @staticmethod
    def _index(rows: _Rows) -> list:
        return [rr.TimeColumn("sample", sequence=np.asarray(rows.seq, dtype=np.int64)),
                rr.TimeColumn("t", duration=np.asarray(rows.t, dtype=float))]

    # ------------------------------------------------------------ end
    def flush(self) -> None:
        """Send what is buffered and flush the sinks."""
        if not self.enabled or self._closed:
            return
        self._send_rows()
        self.rec.flush(timeout_sec=10.0)

    def close(self) -> None:
        """Flush and disconnect (writes the .rrd footer). Idempotent."""
        if not self.enabled or self._closed:
            return
        try:
            self._send_rows()
            self.rec.flush(timeout_sec=10.0)
        finally:
            self._closed = True
            self.rec.disconnect()

    def __enter__(self) -> EstimatorView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
