"""The information state of the online fit: the one place that keeps it consistent.

Everything the estimator knows about the samples it used lives here, in the
normalised coordinates u = (x - x0) / scale (see :mod:`online.quadric`):

- ``z``: the augmented quadric information Z = sum w psi psi^T (10, 10);
- ``moments``: the accelerometer x magnetometer moments (:mod:`online.accel_moments`);
- ``coverage``: the direction cells the samples fell in (:mod:`online.coverage`);
- ``z_prior``: the stabilised-forgetting prior (information of ideal samples on
  the calibration in force) and when it was set;
- ``snapshot``: Z at the latest drift check, so Z - lambda^k snapshot is the
  exact information of the samples since.

These change together: forgetting decays all the sums by the same factor, a
change of normalisation maps Z, the prior, the snapshot and the moments alike,
a sample taken back out leaves all of them. Each such change is one method
here (:meth:`fold`, :meth:`remove`, :meth:`decay_to`, :meth:`rescale`,
:meth:`renormalise`, :meth:`restart`, :meth:`reseed`), so no caller can update
one sum and forget another.
"""

from __future__ import annotations

import math

import numpy as np

from . import accel_moments, quadric
from .config import EstimatorConfig
from .coverage import N_COARSE, CoverageMap
from .extraction import symmetric_sqrt
from .types import Ellipsoid, FitModel

#: Ideal samples (nearly uniform directions on the calibration in force) whose
#: information makes up the prior; a fixed number, the weight is spread over them.
PRIOR_DIRECTIONS = 80


def fibonacci_directions(n: int) -> np.ndarray:
    """n nearly uniform unit vectors (N, 3)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = math.pi * (3.0 - math.sqrt(5.0)) * i
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


class InformationState:
    """Z, moments, coverage, prior and drift snapshot of the samples used (see module).

    Attributes are public for reading (textbook state, as in filterpy); every
    change goes through a method. ``lam`` is the forgetting factor in force (the
    configured one, or the drift memory's), ``ref_pos`` the arrival position the
    decayed sums refer to.
    """

    def __init__(self, config: EstimatorConfig) -> None:
        self.config = config
        self.lam = config.forgetting_factor
        self.x0: np.ndarray | None = None  # set by the first sample (or a warm start)
        self.scale = 1.0
        self.z = np.zeros((quadric.N_AUG, quadric.N_AUG))
        self.moments = np.zeros((accel_moments.N_MOM, accel_moments.N_MOM))
        self.coverage: CoverageMap | None = None
        self.z_prior: np.ndarray | None = None
        self.prior_set_at = 0
        self.prior_coverage = 0.0  # data coverage of the fit the prior was anchored on
        self.ref_pos = 0
        self.snapshot: tuple[np.ndarray, int] | None = None
        #: Largest tilt (deg from level, from the gravity direction) of the samples
        #: folded since the last restart; None before any with a gravity direction.
        #: A restricted model is valid within it (its record's validity).
        self.max_tilt_deg: float | None = None

    # ------------------------------------------------------------ start
    def start(self, first: np.ndarray) -> None:
        """Set the normalisation from the first in-range sample (raw units)."""
        self.x0 = first.copy()
        self.scale = float(np.linalg.norm(first)) or 1.0
        self.coverage = CoverageMap(self.x0)

    def start_at(self, e: Ellipsoid) -> None:
        """Warm start: normalise on ``e`` and begin with its prior as the information."""
        self.x0 = e.center.copy()
        self.scale = e.mean_radius
        self.coverage = CoverageMap(self.x0)
        prior = self.prior_information(e)
        self.z = prior.copy()
        if self.lam < 1.0:
            self.z_prior, self.prior_set_at = prior, 0

    # ------------------------------------------------------------ reading
    @property
    def weight(self) -> float:
        """Weight of the samples in Z (their effective count under forgetting)."""
        return float(self.z[quadric.I_ONE, quadric.I_ONE])

    @property
    def accel_weight(self) -> float:
        """Weight of the samples in the accelerometer moments."""
        return float(self.moments[accel_moments.I_ONE, accel_moments.I_ONE])

    def total(self, pos: int) -> np.ndarray:
        """Z with the prior's accumulated part, decayed to arrival position ``pos``."""
        self.decay_to(pos)
        if self.z_prior is None:
            return self.z
        beta = 1.0 - self.lam ** (pos - self.prior_set_at)
        return self.z + beta * self.z_prior

    def since_snapshot(self, pos: int) -> np.ndarray | None:
        """Information of the samples since the snapshot (None without one); Z is
        decayed to ``pos`` already."""
        if self.snapshot is None:
            return None
        snap, at = self.snapshot
        return self.z - self.lam ** (pos - at) * snap

    def coarse_weights(self) -> np.ndarray:
        """Weight per coarse coverage cell (N_COARSE,), zeros before any sample."""
        if self.coverage is None:
            return np.zeros(N_COARSE)
        return self.coverage.coarse_weights()

    def covered_cells(self, center: np.ndarray) -> np.ndarray | None:
        """Coarse cells holding data about ``center`` (None when all are covered)."""
        if self.coverage is None:
            return None
        cov = CoverageMap(center)
        means, w = self.coverage.means()
        cov.add(means, w)
        cells = cov.coarse_weights() >= self.config.min_cell_samples
        return None if np.all(cells) else cells

    # ------------------------------------------------------------ samples
    def fold(self, raw: np.ndarray, acc: np.ndarray, gravity: np.ndarray | None,
             pos: np.ndarray) -> None:
        """Fold used samples (N, 3) at arrival positions ``pos`` (ascending) into
        every sum; ``gravity`` marks the rows whose ``acc`` is a gravity direction
        (None: none is)."""
        last = int(pos[-1])
        self.decay_to(last)
        u = (raw - self.x0) / self.scale
        w = self.lam ** (last - pos).astype(float) if self.lam < 1.0 else None
        self.z += quadric.information(u, w)
        self.coverage.add(raw, w)
        if gravity is not None and np.any(gravity):
            g = acc[gravity]
            cos_tilt = -g[:, 2] / np.linalg.norm(g, axis=1)
            tilt = math.degrees(math.acos(min(1.0, max(-1.0, float(np.min(cos_tilt))))))
            self.max_tilt_deg = tilt if self.max_tilt_deg is None else max(self.max_tilt_deg,
                                                                            tilt)
            r = accel_moments.rows(u[gravity], acc[gravity])
            if w is None:
                self.moments += r.T @ r
            else:
                self.moments += r.T @ (r * w[gravity][:, None])

    def remove(self, raw: np.ndarray, acc: np.ndarray, pos: np.ndarray) -> None:
        """Take samples folded earlier (at arrival positions ``pos``) back out: exact
        in information form. Rows of ``acc`` that are all finite were in the moments."""
        u = (raw - self.x0) / self.scale
        w = self.lam ** (self.ref_pos - pos).astype(float)
        self.z -= quadric.information(u, w)
        self.coverage.add(raw, -w)
        good = np.all(np.isfinite(acc), axis=1)
        if np.any(good):
            r = accel_moments.rows(u[good], acc[good])
            self.moments -= r.T @ (r * w[good][:, None])
        self.snapshot = None

    # ------------------------------------------------------------ forgetting
    def decay_to(self, pos: int) -> None:
        """Apply the forgetting up to arrival position ``pos``."""
        if pos > self.ref_pos and self.lam < 1.0:
            self.z *= self.lam ** (pos - self.ref_pos)
            self.moments *= self.lam ** (pos - self.ref_pos)
            if self.coverage is not None:
                self.coverage.decay(self.lam ** (pos - self.ref_pos))
        self.ref_pos = max(self.ref_pos, pos)

    def rescale(self, keep: float) -> None:
        """Multiply every sum by ``keep`` (what is known counts for less)."""
        self.z *= keep
        self.moments *= keep
        self.coverage.decay(keep)

    def forget_with_memory(self, memory: float, pos: int) -> None:
        """Drift tracking: forget with a memory of ``memory`` samples from ``pos``;
        what is known so far counts as one memory, so the old offset fades now."""
        self.decay_to(pos)
        self.snapshot = None
        self.rescale(min(1.0, memory / max(self.weight, 1.0)))
        self.lam = 1.0 - 1.0 / memory

    def forget_as_configured(self, e: Ellipsoid | None, pos: int) -> None:
        """Back to the configured forgetting at ``pos``, with the prior on ``e``."""
        self.decay_to(pos)
        self.snapshot = None
        if self.z_prior is not None:
            # the prior's accumulated part stays, as constant pseudo-samples
            self.z = self.z + (1.0 - self.lam ** (pos - self.prior_set_at)) * (self.z_prior)
        self.lam = self.config.forgetting_factor
        self.z_prior = None if self.lam >= 1.0 else self.prior_information(e)
        self.prior_set_at = pos

    # ------------------------------------------------------------ prior
    def prior_information(self, e: Ellipsoid) -> np.ndarray:
        """Information of ``prior_weight_samples`` ideal samples on ``e``."""
        w_sqrt = symmetric_sqrt(e.shape)
        pts = e.center + np.linalg.solve(w_sqrt, fibonacci_directions(PRIOR_DIRECTIONS).T).T
        p = quadric.design((pts - self.x0) / self.scale)
        total = self.config.prior_weight_samples
        if self.lam < 1.0:  # a fraction of the memory, so slow change is still followed
            total = min(total, self.config.prior_memory_fraction / (1.0 - self.lam))
        weight = total / PRIOR_DIRECTIONS
        return weight * (p.T @ p)

    def anchor_prior(self, e: Ellipsoid, coverage: float, pos: int) -> None:
        """Anchor the prior on ``e`` at ``pos``; ``coverage`` is the data's coverage."""
        self.z_prior = self.prior_information(e)
        self.prior_coverage = coverage
        self.prior_set_at = pos

    # ------------------------------------------------------------ snapshot
    def take_snapshot(self, pos: int) -> None:
        """Remember Z (decayed to ``pos``) for :meth:`since_snapshot`."""
        self.snapshot = (self.z.copy(), pos)

    # ------------------------------------------------------------ whole-state changes
    def restart(self, lam: float) -> None:
        """Forget everything (the field model changed), forgetting with ``lam`` from now."""
        self.lam = lam
        self.snapshot = None
        self.z = np.zeros_like(self.z)
        self.moments = np.zeros_like(self.moments)
        self.z_prior = None
        self.prior_coverage = 0.0
        self.coverage = CoverageMap(self.x0)
        self.max_tilt_deg = None

    def reseed(self, inliers: np.ndarray, center: np.ndarray) -> None:
        """Restart from the samples ``inliers`` (N, 3) alone, unweighted, with the
        coverage about ``center`` (a robust fit's centre)."""
        p = quadric.design((inliers - self.x0) / self.scale)
        self.z = p.T @ p
        self.snapshot = None
        self.moments = np.zeros_like(self.moments)
        self.coverage = CoverageMap(center)
        self.coverage.add(inliers)
        self.max_tilt_deg = None

    def renormalise(self, pos: int) -> None:
        """Move the normalisation to the current centre and radius when they drifted
        (``renormalise_*`` settings); every sum is mapped exactly."""
        cfg = self.config
        z = self.total(pos)
        e = None
        try:
            theta, _, _ = quadric.solve(z, FitModel.SPHERE)
            e, _ = quadric.ellipsoid_from_theta(theta, self.x0, self.scale)
        except np.linalg.LinAlgError:
            pass
        if e is None:
            return
        x0_new, s_new = e.center, e.mean_radius
        if (
            np.linalg.norm(x0_new - self.x0) < cfg.renormalise_centre_shift * self.scale
            and cfg.renormalise_min_radius_ratio < s_new / self.scale
            < cfg.renormalise_max_radius_ratio
        ):
            return
        lmat = quadric.renormalisation(self.x0, self.scale, x0_new, s_new)
        self.z = quadric.transform_information(self.z, lmat)
        pm = np.linalg.inv(accel_moments.renormalisation(self.x0, self.scale, x0_new, s_new))
        self.moments = pm @ self.moments @ pm.T
        if self.z_prior is not None:
            self.z_prior = quadric.transform_information(self.z_prior, lmat)
        if self.snapshot is not None:
            self.snapshot = (quadric.transform_information(self.snapshot[0], lmat),
                             self.snapshot[1])
        self.x0, self.scale = x0_new.copy(), float(s_new)
        self.coverage.recenter(self.x0)


__all__ = ["PRIOR_DIRECTIONS", "InformationState", "fibonacci_directions"]
