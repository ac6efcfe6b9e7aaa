"""NXP / Freescale sensor-fusion magnetic calibration as run by PJRC MotionCal.

Written from the public description of NXP's eCompass calibration (AN4246) and
MotionCal's ``magcal.c`` / ``rawdata.c`` / ``quality.c`` (summarised in
``../shared/notes/peers.md`` §3); our own numpy code.

- **Buffer**: 650 slots (``MAGBUFFSIZE``). A sample fills the first free slot;
  when the buffer is full, the closest pair of stored samples is found and one of
  the two (at random) is replaced. Newer MotionCal also, once the coverage gaps
  score is below 25, every ``gaps x 10`` samples replaces the stored sample whose
  corrected magnitude is farthest from the fitted B instead (``purge``, on by
  default). Gaps: 100 equal-area regions of the corrected buffer, an empty region
  counts 1, one sample 0.2, two 0.01.
- **Solver**, every 20th sample, chosen by the number of stored samples:
  4-element (>= 40: linear sphere fit, invW = I), 7-element (>= 100: smallest
  eigenvector of the 7x7 scatter of ``[x^2, y^2, z^2, x, y, z, 1]``, a diagonal
  ellipsoid, invW = sqrt(diag A) with A at unit determinant) or 10-element (>= 150:
  smallest eigenvector of the 10x10 scatter, full symmetric A, invW = A^(1/2) at
  unit determinant). Samples are taken relative to the first stored one and
  scaled by the default field (``DEFAULTB``) before the fit.
- **Fit error** (percent): 4-element ``sqrt(E / N) 100 / (2 B^2)`` with E the
  residual sum of squares; 7- and 10-element ``50 sqrt(lambda_min / N) / B^2``
  (B before the unit-determinant normalisation); floors 12 % (4) and 7.5 % (7).
- **Accept** a trial when 15 <= B <= 80 uT and: no calibration yet, or the trial
  error <= the aged error of the one in force, or a higher-order solver gives
  <= 4 %. The aged error of the calibration in force grows by x1.02 per solver
  run and is reset to max(error, 2 %) on acceptance.

The calibration is ``corrected = invW (m - V)`` with ``|corrected| = B``; as ours:
offset V, matrix ``(F / B) invW``.

Approximations: double precision instead of float and int16 counts; the uT
constants are relative to the expected field ``F * gain`` in raw units as if it
were MotionCal's 50 uT default (B window 15..80 uT -> 0.3..1.6, DEFAULTB -> 1);
the aging is MotionCal's per-run x1.02 (NXP's library ages by e every
``FITERRORAGINGSECS`` = 7200 s instead). MotionCal's 10-element loop tests
``valid[j] != -1`` and so also folds the zero-filled empty slots in before the
buffer is full; we use the stored samples only (the evident intent). The closest
pair is tracked incrementally (same result as MotionCal's full O(n^2) search,
ties aside).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from . import CalibrationFailed

MAGBUFFSIZE = 650
MIN4, MIN7, MIN10 = 40, 100, 150
B_MIN, B_MAX = 15.0 / 50.0, 80.0 / 50.0  # relative to the nominal field
SOLVE_EVERY = 20
AGING = 1.02
FLOOR4, FLOOR7 = 12.0, 7.5
HIGHER_ORDER_OK = 4.0
PURGE_GAPS = 25.0


def sphere_region(c: np.ndarray) -> np.ndarray:
    """MotionCal's 100 equal-area regions (0..99) of directions c (N, 3).

    MotionCal's "latitude" is ``atan2(rho, z) - pi / 2``, minus the geographic one;
    kept as it is (the zones are symmetric).
    """
    x, y, z = c[:, 0], c[:, 1], c[:, 2]
    lon = np.arctan2(y, x) + math.pi
    lat = np.arctan2(np.hypot(x, y), z) - math.pi / 2.0
    reg = np.empty(c.shape[0], dtype=np.int64)
    north, south = lat > 1.37046, lat < -1.37046
    temperate = ~north & ~south & ((lat > 0.74776) | (lat < -0.74776))
    tropic = ~north & ~south & ~temperate
    reg[north], reg[south] = 0, 99
    t = np.clip(np.floor(lon * 15.0 / (2 * math.pi)), 0, 14).astype(np.int64)
    reg[temperate] = np.where(lat[temperate] > 0, t[temperate] + 1, t[temperate] + 84)
    t = np.clip(np.floor(lon * 34.0 / (2 * math.pi)), 0, 33).astype(np.int64)
    reg[tropic] = np.where(lat[tropic] >= 0, t[tropic] + 16, t[tropic] + 50)
    return reg


def _region_one(x: float, y: float, z: float) -> int:
    """sphere_region of one direction (scalar arithmetic, same bins)."""
    lon = math.atan2(y, x) + math.pi
    lat = math.atan2(math.hypot(x, y), z) - math.pi / 2.0
    if lat > 1.37046:
        return 0
    if lat < -1.37046:
        return 99
    if lat > 0.74776 or lat < -0.74776:
        t = min(max(math.floor(lon * 15.0 / (2 * math.pi)), 0), 14)
        return t + 1 if lat > 0 else t + 84
    t = min(max(math.floor(lon * 34.0 / (2 * math.pi)), 0), 33)
    return t + 16 if lat >= 0 else t + 50


_GAP_WEIGHT = {0: 1.0, 1: 0.2, 2: 0.01}


def gaps_error(corrected: np.ndarray) -> float:
    """MotionCal's surface gap error (0..100) of corrected points (N, 3)."""
    counts = np.bincount(sphere_region(corrected), minlength=100)
    return float(np.sum(counts == 0) + 0.2 * np.sum(counts == 1) + 0.01 * np.sum(counts == 2))


# ------------------------------------------------------------------ solvers
def fit4(pts: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray, float, float]:
    """4-element: linear sphere fit. Returns (V, invW = I, B, fit error %)."""
    o = pts[0]
    x = (pts - o) / scale
    y = np.sum(x * x, axis=1)
    a = np.column_stack([x, np.ones(len(x))])
    beta, *_ = np.linalg.lstsq(a, y, rcond=None)
    res = y - a @ beta
    e = float(res @ res)
    v = 0.5 * beta[:3]
    b2 = beta[3] + v @ v
    b = math.sqrt(abs(b2))
    err = math.sqrt(e / len(x)) * 100.0 / (2.0 * b * b)
    return v * scale + o, np.eye(3), b * scale, err


def _smallest_eigvec(rows: np.ndarray) -> tuple[float, np.ndarray]:
    w, vec = np.linalg.eigh(rows.T @ rows)
    return float(w[0]), vec[:, 0]


def fit7(pts: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray, float, float]:
    """7-element: diagonal ellipsoid by eigen-decomposition."""
    o = pts[0]
    x = (pts - o) / scale
    rows = np.column_stack([x * x, x, np.ones(len(x))])
    lam, v = _smallest_eigvec(rows)
    a = v[:3].copy()
    det = float(np.prod(a))
    if det < 0:
        a, v = -a, -v
        det = -det
    if det == 0:
        raise np.linalg.LinAlgError("7-element fit: singular diagonal")
    vv = -0.5 * v[3:6] / a
    ftmp = -v[6] + float(np.sum(a * vv * vv))
    err = 50.0 * math.sqrt(abs(lam) / len(x)) / abs(ftmp)
    a_n = a * det ** (-1.0 / 3.0)
    b = math.sqrt(abs(ftmp)) * det ** (-1.0 / 6.0)
    invw = np.diag(np.sqrt(np.abs(a_n)))
    return vv * scale + o, invw, b * scale, err


def fit10(pts: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray, float, float]:
    """10-element: full symmetric ellipsoid by eigen-decomposition."""
    o = pts[0]
    x = (pts - o) / scale
    px, py, pz = x.T
    rows = np.column_stack([px * px, 2 * px * py, 2 * px * pz, py * py, 2 * py * pz, pz * pz,
                            px, py, pz, np.ones(len(x))])
    lam, v = _smallest_eigvec(rows)
    a = np.array([[v[0], v[1], v[2]], [v[1], v[3], v[4]], [v[2], v[4], v[5]]])
    det = float(np.linalg.det(a))
    if det < 0:
        a, v = -a, -v
        det = -det
    if det == 0:
        raise np.linalg.LinAlgError("10-element fit: singular A")
    vv = -0.5 * np.linalg.solve(a, v[6:9])
    b = math.sqrt(abs(float(vv @ a @ vv) - v[9]))
    err = 50.0 * math.sqrt(abs(lam) / len(x)) / (b * b)
    a_n = a * det ** (-1.0 / 3.0)
    b *= det ** (-1.0 / 6.0)
    w, ev = np.linalg.eigh(a_n)
    invw = (ev * np.sqrt(np.abs(w))) @ ev.T
    return vv * scale + o, invw, b * scale, err


class MotionCal:
    """The buffer, solver cadence and accept rule; feed with :meth:`add`."""

    def __init__(self, field_strength: float, *, gain: float = 1.0, purge: bool = True,
                 seed: int = 0) -> None:
        self.field_strength = float(field_strength)
        self.scale = float(field_strength) * float(gain)
        self.purge = purge
        self.rng = np.random.default_rng(seed)
        self.buf = np.zeros((MAGBUFFSIZE, 3))
        self.n = 0
        # nearest stored neighbour of every stored sample (squared distance, index)
        self._rowmin = np.full(MAGBUFFSIZE, np.inf)
        self._rowarg = np.zeros(MAGBUFFSIZE, dtype=np.int64)
        self.waitcount = 0
        self.runcount = 0
        self.valid = 0  # solver order of the calibration in force (0: none)
        self.fit_error = 100.0
        self.fit_error_age = 100.0
        self.v = np.zeros(3)
        self.invw = np.eye(3)
        self.b = self.scale
        self.n_runs = 0
        # region (0..99) of every stored sample under the calibration in force, and
        # the counts per region: the gaps score, kept up to date incrementally
        self._reg = np.zeros(MAGBUFFSIZE, dtype=np.int64)
        self._counts = [0] * 100
        self._gaps = 100.0

    # ------------------------------------------------------------ buffer
    def _region(self, pts: np.ndarray) -> np.ndarray:
        return sphere_region((pts - self.v) @ self.invw.T)

    def _recount(self) -> None:
        self._reg[: self.n] = self._region(self.buf[: self.n])
        self._counts = np.bincount(self._reg[: self.n], minlength=100).tolist()
        self._gaps = sum(_GAP_WEIGHT.get(c, 0.0) for c in self._counts)

    def gaps(self) -> float:
        """MotionCal's gaps score of the buffer under the calibration in force."""
        return self._gaps

    def _count(self, r: int, delta: int) -> None:
        c = self._counts[r]
        self._counts[r] = c + delta
        self._gaps += _GAP_WEIGHT.get(c + delta, 0.0) - _GAP_WEIGHT.get(c, 0.0)

    def _store(self, i: int, m: np.ndarray, replacing: bool) -> None:
        if replacing:
            self._count(int(self._reg[i]), -1)
        c = self.invw @ (m - self.v)
        r = _region_one(float(c[0]), float(c[1]), float(c[2]))
        self._reg[i] = r
        self._count(r, +1)
        self.buf[i] = m
        cnt = self.n
        diff = self.buf[:cnt] - m
        d2 = np.einsum("ij,ij->i", diff, diff)
        d2[i] = np.inf
        # row i from scratch
        j = int(np.argmin(d2))
        rowmin, rowarg = self._rowmin[:cnt], self._rowarg[:cnt]
        # other rows: a closer new neighbour, or their nearest was the old slot i
        stale = rowarg == i
        closer = d2 < rowmin
        rowmin[closer] = d2[closer]
        rowarg[closer] = i
        rowmin[i], rowarg[i] = d2[j], j
        stale &= ~closer
        stale[i] = False
        for k in np.nonzero(stale)[0]:
            diff = self.buf[:cnt] - self.buf[k]
            dk = np.einsum("ij,ij->i", diff, diff)
            dk[k] = np.inf
            jj = int(np.argmin(dk))
            rowmin[k], rowarg[k] = dk[jj], jj

    def _closest_pair_member(self) -> int:
        k = int(np.argmin(self._rowmin[: self.n]))
        j = int(self._rowarg[k])
        return k if self.rng.random() < 0.5 else j

    def _discard_index(self) -> int:
        if self.purge and self.valid:
            gaps = self.gaps()
            if gaps < PURGE_GAPS:
                self.runcount += 1
                if self.runcount > int(max(gaps, 1.0) * 10.0):
                    self.runcount = 0
                    c = (self.buf - self.v) @ self.invw.T
                    err = np.abs(np.linalg.norm(c, axis=1) - self.b)
                    return int(np.argmax(err))
            else:
                self.runcount = 0
        return self._closest_pair_member()

    def add(self, m: np.ndarray) -> None:
        """One raw sample: store it, run the solver every 20th sample."""
        if self.n < MAGBUFFSIZE:
            self.n += 1
            self._store(self.n - 1, m, replacing=False)
        else:
            self._store(self._discard_index(), m, replacing=True)
        self._run()

    # ------------------------------------------------------------ solver
    def _run(self) -> None:
        self.waitcount += 1
        if self.waitcount < SOLVE_EVERY:
            return
        self.waitcount = 0
        count = self.n
        if count < MIN4:
            return
        self.n_runs += 1
        if self.valid:
            self.fit_error_age *= AGING
        pts = self.buf[:count]
        try:
            if count < MIN7:
                order, (v, invw, b, err) = 4, fit4(pts, self.scale)
                err = max(err, FLOOR4)
            elif count < MIN10:
                order, (v, invw, b, err) = 7, fit7(pts, self.scale)
                err = max(err, FLOOR7)
            else:
                order, (v, invw, b, err) = 10, fit10(pts, self.scale)
        except (np.linalg.LinAlgError, ValueError, ZeroDivisionError):
            return
        if not (np.all(np.isfinite(v)) and np.all(np.isfinite(invw)) and math.isfinite(b)):
            return
        if not B_MIN * self.scale <= b <= B_MAX * self.scale:
            return
        if (self.valid == 0 or err <= self.fit_error_age
                or (order > self.valid and err <= HIGHER_ORDER_OK)):
            self.valid = order
            self.fit_error = err
            self.fit_error_age = max(err, 2.0)
            self.b = b
            self.v = v
            self.invw = invw
            self._recount()

    def calibration(self) -> tuple[np.ndarray, np.ndarray] | None:
        if not self.valid:
            return None
        return self.v.copy(), self.invw * (self.field_strength / self.b)


def _run(raw: np.ndarray, field_strength: float, gain: float, stops: Sequence[int],
         purge: bool) -> tuple[MotionCal, list]:
    mc = MotionCal(field_strength, gain=gain, purge=purge)
    pts = np.asarray(raw, dtype=float)
    out = []
    i = 0
    for stop in stops:
        while i < min(stop, pts.shape[0]):
            if np.all(np.isfinite(pts[i])):
                mc.add(pts[i])
            i += 1
        out.append(mc.calibration())
    return mc, out


def calibrate(raw: np.ndarray, accel: np.ndarray | None, field_strength: float, *,
              gain: float = 1.0, purge: bool = True, **_options: object,
              ) -> tuple[np.ndarray, np.ndarray]:
    """Every sample in order; the calibration in force at the end."""
    n = np.asarray(raw).shape[0]
    mc, out = _run(raw, field_strength, gain, [n], purge)
    if out[-1] is None:
        raise CalibrationFailed(
            f"MotionCal: no calibration accepted after {n} samples ({mc.n} stored, "
            f"{mc.n_runs} solver runs)")
    return out[-1]


def curve(raw: np.ndarray, accel: np.ndarray | None, field_strength: float,
          checkpoints: Sequence[int], *, gain: float = 1.0, purge: bool = True,
          **_options: object) -> list:
    """The calibration in force after each checkpoint (None before the first)."""
    _, out = _run(raw, field_strength, gain, checkpoints, purge)
    return [None if r is None else (n, r[0], r[1]) for n, r in zip(checkpoints, out, strict=True)]
