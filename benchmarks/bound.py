"""Cramér-Rao lower bound of attitude-independent calibration, and its heading error.

Model
-----
The sensor reads ``m_i = W^-1 h_i + b + n_i`` (raw units), ``n_i ~ N(0, sigma^2 I)``
independent, with the true field ``|h_i| = F`` known in magnitude but not in
direction (attitude independent: no attitude reference). The calibration is the
offset ``b`` (3) and a **symmetric** positive definite ``W`` (6): with ``W``
symmetric the rotation that magnetometer data cannot determine is already
fixed (``W K`` is a rotation for the true ``K``: ``W = (K K^T)^(-1/2)``), so the
9 parameters ``theta = (b, W11, W22, W33, W12, W13, W23)`` are identifiable.

Fisher information
------------------
Write ``h_i = F u_i`` with ``u_i`` a unit vector: every sample brings two nuisance
parameters (the direction of ``u_i`` on the sphere). The mean of ``m_i`` is
``mu_i = F W^-1 u_i + b``; its derivatives are

- ``d mu_i / d b = I``;
- ``d mu_i / d W = -W^-1 (dW) d_i`` with ``d_i = m_i - b = F W^-1 u_i`` (noise free);
- ``d mu_i / d u_i = F W^-1 T_i`` with ``T_i`` (3 x 2) a basis of the tangent plane
  at ``u_i``.

For Gaussian noise the Fisher information of ``(theta, u_1..u_N)`` is
``sum_i J_mu,i^T J_mu,i / sigma^2``; the ``u_i`` enter only sample i, so the
information left for theta after eliminating them (the Schur complement, which
is what the bound on theta uses) is a sum over samples of the projection of
``d mu_i / d theta`` onto the normal of the 2-D range of ``W^-1 T_i``. That normal
is ``v_i = W u_i`` (``(W^-1 t)^T W u = t^T u = 0`` for ``t`` tangent, W symmetric),
so

    J = sum_i a_i a_i^T / (sigma^2 |W u_i|^2),   a_i = (d mu_i / d theta)^T v_i,

with ``a_i = (-W u_i ; u_i^T (dW) d_i)``: the entries for the diagonal W_jj are
``u_j d_j``, for W_jk (j != k) ``u_j d_k + u_k d_j`` (up to a common sign). This is
the same as linearising the residual ``r_i = |W (m_i - b)| - F``: its gradient in
theta is ``a_i`` (with ``g_i = W (m_i - b) / |W (m_i - b)| = u_i`` at the truth) and
its noise variance ``sigma^2 |W^T g_i|^2 = sigma^2 |W u_i|^2``. The elimination of
the attitudes is exact; nothing is approximated beyond the model itself.
``CRB = J^-1`` bounds the covariance of any unbiased estimate of theta.

Heading error
-------------
The calibration-alone heading error of a calibration ``(b', W')`` on a recording
is :func:`magsphere.sim.heading_error_deg` (best constant rotation
removed, tilt-compensated with the true roll and pitch, RMS over the used
samples). Linearised about the truth, ``e_i = G_i dtheta``, with the Jacobian
``G`` (N x 9) taken by central differences of that same function, so the Kabsch
rotation and the heading formula are differentiated exactly as they are scored.
The bound on the mean squared heading error is

    E[RMS^2] >= trace(G CRB G^T) / N,

and the table's "bound" is its square root (degrees). Quantisation with step q
is counted as extra white noise, ``sigma^2 + q^2 / 12`` (an approximation: it is
uniform and not independent of the signal).

Check
-----
``python -m benchmarks.bound`` draws 200 noise realisations on fixed attitudes
and distortion and compares ``sqrt(mean(RMS^2))`` of efficient batch fits with the
bound: :func:`online.batch.fit_batch` and :func:`ml_fit` (the weighted geometric
fit, weights ``1 / |W g_i|^2``, which is the maximum-likelihood estimate of this
model); both should be within ~10 % of it.
"""

from __future__ import annotations

import os
import sys

_NUMPY_WAS_IMPORTED = "numpy" in sys.modules
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one core: set before numpy is imported

import argparse  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402

import numpy as np  # noqa: E402
import scipy.optimize  # noqa: E402
from magsphere.online.batch import fit_batch  # noqa: E402
from magsphere.online.extraction import calibration_from_ellipsoid  # noqa: E402
from magsphere.online.types import CalibrationError, FitQuality  # noqa: E402

from benchmarks._common import machine_line, pinning_warning, table  # noqa: E402
from magsphere import sim  # noqa: E402

_ROWS = np.array([0, 1, 2, 0, 0, 1])
_COLS = np.array([0, 1, 2, 1, 2, 2])
_Q = FitQuality(0, 0.0, 0.0, 0.0, True)


def sym_from_params(w6: np.ndarray) -> np.ndarray:
    """Symmetric W from (W11, W22, W33, W12, W13, W23)."""
    w = np.empty((3, 3))
    w[_ROWS, _COLS] = w6
    w[_COLS, _ROWS] = w6
    return w


def true_parameters(distortion: sim.Distortion) -> tuple[np.ndarray, np.ndarray]:
    """(b, W): the true offset and the symmetric ``W = (K K^T)^(-1/2)``."""
    k = distortion.k
    evals, evecs = np.linalg.eigh(k @ k.T)
    w = (evecs / np.sqrt(evals)) @ evecs.T
    return distortion.offset.copy(), w


def effective_sigma(rec: sim.Recording) -> float:
    """Per-axis noise (raw units) including quantisation as ``q^2 / 12``."""
    return math.sqrt(rec.noise_std_raw ** 2 + rec.quantization ** 2 / 12.0)


def fisher_information(raw_clean: np.ndarray, b: np.ndarray, w: np.ndarray, sigma: float,
                       ) -> np.ndarray:
    """J (9, 9) for theta = (b, W sym) from noise-free samples (N, 3)."""
    d = np.asarray(raw_clean, dtype=float) - b
    v = d @ w  # W d_i (rows; W symmetric)
    u = v / np.linalg.norm(v, axis=1, keepdims=True)
    wu = u @ w
    a = np.empty((d.shape[0], 9))
    a[:, :3] = -wu
    a[:, 3:6] = u * d
    r, c = _ROWS[3:], _COLS[3:]
    a[:, 6:] = u[:, r] * d[:, c] + u[:, c] * d[:, r]
    weight = 1.0 / (sigma * sigma * np.einsum("ij,ij->i", wu, wu))
    return a.T @ (a * weight[:, None])


def heading_jacobian(rec: sim.Recording, b: np.ndarray, w: np.ndarray,
                     rel_step: float = 1e-6) -> np.ndarray:
    """d e_i / d theta (N_used, 9) by central differences of ``heading_error_deg``."""
    theta = np.concatenate([b, w[_ROWS, _COLS]])
    scale = np.concatenate([np.full(3, rec.field_strength * rec.distortion.raw_scale),
                            np.full(6, float(np.linalg.norm(w)))])
    used = ~rec.disturbed
    cols = []
    for j in range(9):
        h = rel_step * scale[j]
        errs = []
        for sgn in (1.0, -1.0):
            t = theta.copy()
            t[j] += sgn * h
            e = sim.heading_error_deg(t[:3], sym_from_params(t[3:]), rec)
            errs.append(e.per_sample_deg[used])
        cols.append((errs[0] - errs[1]) / (2.0 * h))
    return np.column_stack(cols)


@dataclass(frozen=True)
class Bound:
    """The bound for one recording."""

    rms_deg: float  # sqrt(trace(G CRB G^T) / N): bound on the RMS heading error
    crb: np.ndarray  # (9, 9) parameter covariance bound
    fisher: np.ndarray  # (9, 9)
    g: np.ndarray  # (N_used, 9) heading Jacobian, deg per parameter unit
    sigma: float  # per-axis noise used, raw units
    offset_rms_rel: float  # sqrt(trace(K^-1 CRB_b K^-T)) / F: offset bound, fraction of F

    def heading_rms(self, dtheta: np.ndarray) -> float:
        """Linearised RMS heading error (deg) of a parameter error dtheta (9,)."""
        e = self.g @ dtheta
        return float(np.sqrt(np.mean(e * e)))


def heading_bound(rec: sim.Recording, sigma: float | None = None) -> Bound:
    """The CRB of rec (its distortion, attitudes and noise) and its heading error.

    The samples marked ``disturbed`` are left out of both the information and the
    heading error (an ideal method rejects them). ``sigma``: per-axis noise, raw
    units (default :func:`effective_sigma`).
    """
    s = effective_sigma(rec) if sigma is None else float(sigma)
    b, w = true_parameters(rec.distortion)
    used = ~rec.disturbed
    raw_clean = np.asarray(rec.raw_clean)[used] - np.asarray(rec.offset_drift)[used]
    j = fisher_information(raw_clean, b, w, s)
    crb = np.linalg.inv(j)
    crb = 0.5 * (crb + crb.T)
    g = heading_jacobian(rec, b, w)
    rms = math.sqrt(max(float(np.trace(g @ crb @ g.T)) / g.shape[0], 0.0))
    kinv = np.linalg.inv(rec.distortion.k)
    off = math.sqrt(float(np.trace(kinv @ crb[:3, :3] @ kinv.T))) / rec.field_strength
    return Bound(rms, crb, j, g, s, off)


def bound_curve(rec: sim.Recording, ns: list[int], bound: Bound | None = None,
                ) -> list[float | None]:
    """The heading bound (deg) of a calibration from the first n samples, for each n.

    The information is that of the first n samples (disturbed ones left out), the
    heading error is scored on the whole recording as in :func:`heading_bound`.
    None where the information is singular (too few samples).
    """
    bd = heading_bound(rec) if bound is None else bound
    b, w = true_parameters(rec.distortion)
    used = ~rec.disturbed
    raw_clean = np.asarray(rec.raw_clean) - np.asarray(rec.offset_drift)
    gtg = bd.g.T @ bd.g / bd.g.shape[0]
    out: list[float | None] = []
    for n in ns:
        sel = np.nonzero(used[:n])[0]
        if sel.shape[0] < 9:
            out.append(None)
            continue
        j = fisher_information(raw_clean[sel], b, w, bd.sigma)
        try:
            crb = np.linalg.inv(j)
        except np.linalg.LinAlgError:
            out.append(None)
            continue
        v = float(np.trace(gtg @ crb))
        out.append(math.sqrt(v) if v >= 0 and np.linalg.cond(j) < 1e14 else None)
    return out


# ------------------------------------------------------------------ ML fit
def _residuals(p: np.ndarray, x: np.ndarray, wt: np.ndarray) -> np.ndarray:
    v = (x - p[:3]) @ sym_from_params(p[3:])
    return (np.sqrt(np.einsum("ij,ij->i", v, v)) - 1.0) * wt


def _jacobian(p: np.ndarray, x: np.ndarray, wt: np.ndarray) -> np.ndarray:
    w = sym_from_params(p[3:])
    d = x - p[:3]
    v = d @ w
    n = np.sqrt(np.einsum("ij,ij->i", v, v))
    g = v / n[:, None]
    jac = np.empty((x.shape[0], 9))
    jac[:, :3] = -(g @ w)
    jac[:, 3:6] = g * d
    r, c = _ROWS[3:], _COLS[3:]
    jac[:, 6:] = g[:, r] * d[:, c] + g[:, c] * d[:, r]
    return jac * wt[:, None]


def ml_fit(raw: np.ndarray, field_strength: float, rounds: int = 3,
           ) -> tuple[np.ndarray, np.ndarray]:
    """Maximum-likelihood (weighted geometric) fit: (offset, matrix = F W).

    Minimises ``sum (|W (m - b)| - 1)^2 / |W g|^2`` (W symmetric, unit field), the
    weights re-evaluated ``rounds`` times; starts from :func:`online.batch.fit_batch`.
    """
    pts = np.asarray(raw, dtype=float)
    e = fit_batch(pts)
    mu = pts.mean(axis=0)
    s = float(np.sqrt(np.mean(np.sum((pts - mu) ** 2, axis=1))))
    x = (pts - mu) / s
    evals, evecs = np.linalg.eigh(e.shape)
    w0 = (evecs * np.sqrt(evals)) @ evecs.T * s
    p = np.concatenate([(e.center - mu) / s, w0[_ROWS, _COLS]])
    for _ in range(rounds):
        w = sym_from_params(p[3:])
        v = (x - p[:3]) @ w
        g = v / np.linalg.norm(v, axis=1, keepdims=True)
        wg = g @ w
        wt = 1.0 / np.linalg.norm(wg, axis=1)
        wt *= math.sqrt(len(wt) / float(wt @ wt))
        res = scipy.optimize.least_squares(_residuals, p, jac=_jacobian, method="lm",
                                           args=(x, wt))
        p = res.x
    w = sym_from_params(p[3:]) / s
    return mu + s * p[:3], field_strength * w


# ------------------------------------------------------------------ Monte Carlo check
def _batch_cal(raw: np.ndarray, f: float) -> tuple[np.ndarray, np.ndarray]:
    cal = calibration_from_ellipsoid(fit_batch(raw), _Q, field_strength=f)
    return np.array(cal.offset), np.array(cal.matrix)


def scenario(seed: int = 0, n: int = 3000, noise_rel: float = 0.005) -> sim.Recording:
    """The check's recording: full tumble, random distortion, 0.5 % noise."""
    rng = np.random.default_rng([7, seed])
    dist = sim.Distortion.random(rng, 50.0)
    return sim.tumble(n, rng, distortion=dist, noise_rel=noise_rel)


_FIT_ERRORS: tuple[type[BaseException], ...] = (CalibrationError, ValueError,
                                                np.linalg.LinAlgError)


def monte_carlo(rec: sim.Recording, fits: dict, draws: int | dict[str, int], seed: int = 1,
                errors: tuple[type[BaseException], ...] = _FIT_ERRORS,
                ) -> dict[str, dict[str, float]]:
    """``sqrt(mean(RMS^2))`` over noise draws for each fit, and its ratio to the bound.

    ``fits``: name -> function(raw, F) -> (offset, matrix). The attitudes and the
    distortion are those of ``rec``; only the noise is drawn again (the same draws,
    in the same order, for every fit). ``draws``: one count, or one per fit name.
    A fit raising one of ``errors`` counts as failed for that draw.
    """
    bound = heading_bound(rec)
    clean = np.asarray(rec.raw_clean)
    out: dict[str, dict[str, float]] = {}
    for name, fn in fits.items():
        rng = np.random.default_rng([11, seed])
        n_draws = draws[name] if isinstance(draws, dict) else draws
        ms, fails, t = [], 0, 0.0
        for _ in range(n_draws):
            raw = clean + rng.normal(0.0, bound.sigma, clean.shape)
            t0 = time.perf_counter()
            try:
                off, mat = fn(raw, rec.field_strength)
            except errors:
                fails += 1
                continue
            t += time.perf_counter() - t0
            ms.append(sim.heading_error_deg(off, mat, rec).rms_deg ** 2)
        rms = math.sqrt(float(np.mean(ms))) if ms else math.nan
        se = (0.5 * rms * float(np.std(ms)) / float(np.mean(ms)) / math.sqrt(len(ms))
              if len(ms) > 1 else math.nan)
        out[name] = {"rms": rms, "se": se, "ratio": rms / bound.rms_deg, "fails": fails,
                     "draws": n_draws, "seconds": t}
    out["_bound"] = {"rms": bound.rms_deg, "offset_rel": bound.offset_rms_rel}
    return out


def check_table(res: dict[str, dict[str, float]]) -> str:
    rows = []
    b = res["_bound"]["rms"]
    for name, r in res.items():
        if name.startswith("_"):
            continue
        rows.append([name, f"{r['draws'] - r['fails']}/{r['draws']}", f"{r['rms']:.4f}",
                     f"± {r['se']:.4f}", f"{b:.4f}", f"{r['ratio']:.3f}",
                     "yes" if abs(r["ratio"] - 1.0) <= 0.10 else "NO"])
    return table(["estimator", "fits", "sqrt(mean RMS^2) deg", "std. error", "bound deg",
                  "ratio", "within 10 %"], rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--draws", type=int, default=200, help="noise draws (default 200)")
    ap.add_argument("--quick", action="store_true", help="40 draws")
    args = ap.parse_args(argv)
    draws = 40 if args.quick else args.draws
    warn = pinning_warning(_NUMPY_WAS_IMPORTED)
    if warn:
        print(warn)
    print(f"### Cramér-Rao bound: Monte Carlo check\n\n{machine_line()}\n")
    rec = scenario()
    res = monte_carlo(rec, {"fit_batch": _batch_cal, "ml_fit": ml_fit}, draws)
    print(f"Full tumble, 3000 samples, `Distortion.random`, 0.5 % noise; {draws} noise draws "
          f"on the same attitudes. Bound on the offset: "
          f"{100 * res['_bound']['offset_rel']:.4f} % of F (RMS of the 3 components in field "
          "units).\n")
    print(check_table(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
