"""ArduPilot-style onboard compass calibration (``AP_Compass/CompassCalibrator``).

Written from the public description of ArduPilot's onboard calibrator (the
``CompassCalibrator`` state machine, its constants and its acceptance test, as
summarised in ``../shared/notes/peers.md`` §1); our own numpy code.

What it does, per arriving sample:

1. **Collect** (step one): a sample goes into a 300-slot buffer only if it is at
   least ``min_distance = radius * 2 sin(theta / 2)`` away from *every* stored raw
   sample, with the circle-packing angle for 300 points: ``F = 2*300 - 4`` faces,
   ``A = 4 pi / (3 F) + pi / 3``, ``theta = acos(cos A / (1 - cos A)) / 2``
   (6.3 deg, min_distance ~ 0.11 radius). The radius starts at 200 mG.
2. **Fit**: once the buffer is full, one Levenberg-Marquardt iteration per
   ``update`` (one per arriving sample here). Step one: the offset starts at minus
   the sample mean, then 10 sphere iterations (radius, offset). If the fitness
   (mean squared residual) never changed, the attempt fails. Otherwise the buffer
   is shuffled and thinned with the distance rule at the new radius
   (``thin_samples``), it refills (step two), then 15 more sphere iterations and 20
   ellipsoid iterations (offset, diagonal, off-diagonal: 9 parameters; the radius
   is held) run. The LM is ArduPilot's: two trial steps with damping lambda and
   lambda / 10, keep the better if it lowers the fitness, lambda x10 / /10.
3. **Accept** (``fit_acceptable``): fitness not NaN, 150 < radius < 950 mG,
   |offset_i| < ``COMPASS_OFFS_MAX`` (1800 mG), 0.2 < diag_i < 5, |offdiag_i| < 1 and
   RMS residual <= tolerance. Then ``fix_radius``: the scale correction
   ``expected / radius`` must be within [1/1.5, 1.5]. A failed attempt restarts
   with an empty buffer (``retry``).

The residual is ``radius - |S (m + offset)|`` with S symmetric
``[[dx, ox, oy], [ox, dy, oz], [oy, oz, dz]]``; ArduPilot's offset has the
opposite sign of ours. The calibration it ends with is
``corrected = (F / radius) S (m - (-offset))``.

Approximations (where this differs from the original):

- Absolute constants in mG are made relative to the expected field in raw units
  ``F * gain`` as if it were ArduPilot's 500 mG: initial radius 200 mG -> 0.4,
  radius window 150..950 mG -> 0.3..1.9, ``COMPASS_OFFS_MAX`` 1800 mG -> 3.6 (all
  times ``F * gain``); the default tolerance ``COMPASS_CAL_FIT`` = 16 mG becomes
  3.2 % of the fitted radius.
- ``fix_radius`` uses the given field strength F in place of the WMM intensity
  at the GPS position (ArduPilot skips it without a GPS fix).
- Orientation auto-detection (``calculate_orientation``, needs the AHRS attitude
  of every sample) is not run: the mounting is taken as correct.
- Double precision instead of float; samples are not rounded to int16 x 8.
- The 1 s no-sample timeout and the start delay do not apply to a recording.
- One fit iteration per arriving sample (ArduPilot runs ``update`` from its main
  loop, typically faster than the compass rate, so it finishes somewhat sooner in
  samples than here).
- The Fisher-Yates shuffle uses a seeded numpy generator (reproducible).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from . import CalibrationFailed

NUM_SAMPLES = 300
_FACES = 2 * NUM_SAMPLES - 4
_A = 4.0 * math.pi / (3.0 * _FACES) + math.pi / 3.0
_THETA = 0.5 * math.acos(math.cos(_A) / (1.0 - math.cos(_A)))
#: min_distance / radius of the acceptance rule (about 0.11).
MIN_DISTANCE_FACTOR = 2.0 * math.sin(_THETA / 2.0)

# ArduPilot's mG constants, relative to a nominal 500 mG field
_NOMINAL_MG = 500.0
INITIAL_RADIUS = 200.0 / _NOMINAL_MG
RADIUS_MIN, RADIUS_MAX = 150.0 / _NOMINAL_MG, 950.0 / _NOMINAL_MG
OFFSET_MAX = 1800.0 / _NOMINAL_MG
#: COMPASS_CAL_FIT default 16 mG at 500 mG, as a fraction of the fitted radius.
TOLERANCE = 16.0 / _NOMINAL_MG
SCALE_MIN, SCALE_MAX = 1.0 / 1.5, 1.5
_DAMPING = 10.0
_STEP_ONE_ITERATIONS = 10
_STEP_TWO_SPHERE = 15
_STEP_TWO_TOTAL = 35

_COLLECT_ONE, _COLLECT_TWO, _SUCCESS, _FAILED = "step one", "step two", "success", "failed"


class CompassCalibrator:
    """The state machine, fed one raw sample at a time with :meth:`add`."""

    def __init__(self, field_strength: float, *, gain: float = 1.0, retry: bool = True,
                 max_attempts: int = 1000, seed: int = 0) -> None:
        self.field_strength = float(field_strength)
        self.scale = float(field_strength) * float(gain)  # nominal field, raw units
        self.retry = retry
        self.max_attempts = max_attempts
        self.rng = np.random.default_rng(seed)
        self.attempt = 0
        self.failures: list[str] = []
        self.result: tuple[np.ndarray, np.ndarray] | None = None
        self._start()

    # ------------------------------------------------------------ state
    def _start(self) -> None:
        self.attempt += 1
        self.status = _COLLECT_ONE
        self.buf = np.zeros((NUM_SAMPLES, 3))
        self.n = 0
        self.radius = INITIAL_RADIUS * self.scale
        self.offset = np.zeros(3)  # ArduPilot's sign: corrected = S (m + offset)
        self.diag = np.ones(3)
        self.offdiag = np.zeros(3)
        self._initialize_fit()

    def _initialize_fit(self) -> None:
        self.fitness = self._msr(self._params()) if self.n else 1.0e30
        self.sphere_lambda = 1.0
        self.ellipsoid_lambda = 1.0
        self.initial_fitness = self.fitness
        self.fit_step = 0

    def _fail(self, why: str) -> None:
        self.failures.append(why)
        if self.retry and self.attempt < self.max_attempts:
            self._start()
        else:
            self.status = _FAILED

    @property
    def done(self) -> bool:
        return self.status in (_SUCCESS, _FAILED)

    # ------------------------------------------------------------ params
    def _params(self) -> np.ndarray:
        return np.concatenate([[self.radius], self.offset, self.diag, self.offdiag])

    def _set(self, p: np.ndarray) -> None:
        self.radius = float(p[0])
        self.offset, self.diag, self.offdiag = p[1:4].copy(), p[4:7].copy(), p[7:10].copy()

    @staticmethod
    def _softiron(p: np.ndarray) -> np.ndarray:
        dx, dy, dz, ox, oy, oz = p[4:10]
        return np.array([[dx, ox, oy], [ox, dy, oz], [oy, oz, dz]])

    def _pieces(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        pts = self.buf[: self.n]
        s = self._softiron(p)
        u = pts + p[1:4]
        v = u @ s  # S symmetric: rows are (S u_i)^T
        length = np.sqrt(np.einsum("ij,ij->i", v, v))
        return s, u, v, length

    def _msr(self, p: np.ndarray) -> float:
        _, _, _, length = self._pieces(p)
        r = p[0] - length
        return float(np.mean(r * r))

    # ------------------------------------------------------------ input
    def _accept(self, m: np.ndarray, pts: np.ndarray) -> bool:
        if pts.shape[0] == 0:
            return True
        d2 = np.einsum("ij,ij->i", pts - m, pts - m)
        return bool(np.min(d2) >= (self.radius * MIN_DISTANCE_FACTOR) ** 2)

    def add(self, m: np.ndarray) -> None:
        """One raw sample: ``new_sample`` then ``update``."""
        if self.done:
            return
        if self.n < NUM_SAMPLES and self._accept(m, self.buf[: self.n]):
            self.buf[self.n] = m
            self.n += 1
        if self.n == NUM_SAMPLES:
            self._update()

    def _update(self) -> None:
        if self.status == _COLLECT_ONE:
            if self.fit_step >= _STEP_ONE_ITERATIONS:
                if self.fitness == self.initial_fitness or math.isnan(self.fitness):
                    self._fail("sphere fit did not converge")
                    return
                self._thin()
                self._initialize_fit()
                self.status = _COLLECT_TWO
            else:
                if self.fit_step == 0:
                    self.offset = -np.mean(self.buf[: self.n], axis=0)
                    self.fitness = self._msr(self._params())
                    self.initial_fitness = self.fitness
                self._lm(sphere=True)
                self.fit_step += 1
        elif self.status == _COLLECT_TWO:
            if self.fit_step >= _STEP_TWO_TOTAL:
                why = self._acceptable()
                if why:
                    self._fail(why)
                else:
                    s = self._softiron(self._params())
                    self.result = (-self.offset.copy(), s * (self.field_strength / self.radius))
                    self.status = _SUCCESS
            elif self.fit_step < _STEP_TWO_SPHERE:
                self._lm(sphere=True)
                self.fit_step += 1
            else:
                self._lm(sphere=False)
                self.fit_step += 1

    def _thin(self) -> None:
        pts = self.buf[: self.n].copy()
        for i in range(self.n - 1, 0, -1):  # Fisher-Yates
            j = int(self.rng.integers(0, i + 1))
            pts[[i, j]] = pts[[j, i]]
        # ArduPilot: for each i, if it fails the rule against all the others, replace it
        # with the last one and shrink
        keep = list(pts)
        i = 0
        while i < len(keep):
            others = np.array(keep[:i] + keep[i + 1:]) if len(keep) > 1 else np.zeros((0, 3))
            if not self._accept(keep[i], others):
                keep[i] = keep[-1]
                keep.pop()
                if i == len(keep):
                    break
            i += 1
        self.n = len(keep)
        self.buf[:] = 0.0
        if keep:
            self.buf[: self.n] = np.array(keep)

    def _acceptable(self) -> str:
        """'' when ``fit_acceptable`` and ``fix_radius`` pass, else the reason."""
        sc = self.scale
        if math.isnan(self.fitness):
            return "fitness is NaN"
        if not RADIUS_MIN * sc < self.radius < RADIUS_MAX * sc:
            return f"radius {self.radius / sc:.2f} x nominal outside ({RADIUS_MIN}, {RADIUS_MAX})"
        if np.any(np.abs(self.offset) >= OFFSET_MAX * sc):
            return "offset too large"
        if np.any(self.diag <= 0.2) or np.any(self.diag >= 5.0):
            return f"diagonals {np.round(self.diag, 3).tolist()} outside (0.2, 5)"
        if np.any(np.abs(self.offdiag) >= 1.0):
            return "off-diagonals >= 1"
        tol = TOLERANCE * self.radius
        if not self.fitness <= tol * tol:
            return (f"fitness: RMS residual {100 * math.sqrt(self.fitness) / self.radius:.2f} % "
                    f"of the radius > {100 * TOLERANCE:.1f} %")
        correction = sc / self.radius
        if not SCALE_MIN <= correction <= SCALE_MAX:
            return f"bad radius: scale correction {correction:.2f} outside [1/1.5, 1.5]"
        return ""

    # ------------------------------------------------------------ LM
    def _jacobian(self, p: np.ndarray, sphere: bool) -> tuple[np.ndarray, np.ndarray]:
        s, u, v, length = self._pieces(p)
        r = p[0] - length
        inv = 1.0 / np.maximum(length, 1e-300)
        d_off = -(v @ s) * inv[:, None]
        if sphere:
            jac = np.column_stack([np.ones(len(r)), d_off])
        else:
            d_diag = -(u * v) * inv[:, None]
            d_off_diag = -np.column_stack([
                u[:, 1] * v[:, 0] + u[:, 0] * v[:, 1],
                u[:, 2] * v[:, 0] + u[:, 0] * v[:, 2],
                u[:, 2] * v[:, 1] + u[:, 1] * v[:, 2],
            ]) * inv[:, None]
            jac = np.column_stack([d_off, d_diag, d_off_diag])
        return jac, r

    def _lm(self, sphere: bool) -> None:
        p = self._params()
        idx = np.arange(0, 4) if sphere else np.arange(1, 10)
        lam = self.sphere_lambda if sphere else self.ellipsoid_lambda
        jac, r = self._jacobian(p, sphere)
        jtj = jac.T @ jac
        jtfi = jac.T @ r
        eye = np.eye(len(idx))
        try:
            step1 = np.linalg.solve(jtj + lam * eye, jtfi)
            step2 = np.linalg.solve(jtj + lam / _DAMPING * eye, jtfi)
        except np.linalg.LinAlgError:
            return
        p1, p2 = p.copy(), p.copy()
        p1[idx] -= step1
        p2[idx] -= step2
        fit1, fit2 = self._msr(p1), self._msr(p2)
        fitness = self.fitness
        if fit1 > self.fitness and fit2 > self.fitness:
            lam *= _DAMPING
        elif fit2 < self.fitness and fit2 < fit1:
            lam /= _DAMPING
            p1, fitness = p2, fit2
        elif fit1 < self.fitness:
            fitness = fit1
        if sphere:
            self.sphere_lambda = lam
        else:
            self.ellipsoid_lambda = lam
        if not math.isnan(fitness) and fitness < self.fitness:
            self.fitness = fitness
            self._set(p1)


def _run(raw: np.ndarray, field_strength: float, gain: float, stops: Sequence[int],
         ) -> tuple[CompassCalibrator, list[tuple[np.ndarray, np.ndarray] | None]]:
    cal = CompassCalibrator(field_strength, gain=gain)
    out: list[tuple[np.ndarray, np.ndarray] | None] = []
    pts = np.asarray(raw, dtype=float)
    i = 0
    for stop in stops:
        while i < min(stop, pts.shape[0]):
            if cal.done:
                i = min(stop, pts.shape[0])
                break
            if np.all(np.isfinite(pts[i])):
                cal.add(pts[i])
            i += 1
        out.append(cal.result)
    return cal, out


def calibrate(raw: np.ndarray, accel: np.ndarray | None, field_strength: float, *,
              gain: float = 1.0, **_options: object) -> tuple[np.ndarray, np.ndarray]:
    """Feed every sample in order; the calibration of the first successful attempt."""
    n = np.asarray(raw).shape[0]
    cal, out = _run(raw, field_strength, gain, [n])
    if out[-1] is None:
        where = {_COLLECT_ONE: "collecting (step one)", _COLLECT_TWO: "collecting (step two)"}
        state = where.get(cal.status, cal.status)
        last = f"; last failure: {cal.failures[-1]}" if cal.failures else ""
        raise CalibrationFailed(
            f"ArduPilot: no calibration after {n} samples: {state}, attempt {cal.attempt}, "
            f"{cal.n}/{NUM_SAMPLES} samples in the buffer{last}")
    return out[-1]


def curve(raw: np.ndarray, accel: np.ndarray | None, field_strength: float,
          checkpoints: Sequence[int], *, gain: float = 1.0, **_options: object) -> list:
    """The calibration in force (None before SUCCESS) after each checkpoint."""
    _, out = _run(raw, field_strength, gain, checkpoints)
    return [None if r is None else (n, r[0], r[1]) for n, r in zip(checkpoints, out, strict=True)]
