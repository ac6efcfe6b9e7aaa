"""Candidate fits: solve the models the coverage allows and measure their gate figures.

The model follows the coverage: the full ellipsoid when the sphere is covered,
the horizontal-plane model when the vehicle only turns level, offset only
(sphere) when coverage is low, never an ellipsoid fitted to a strip. Each fit
is measured (condition, fit error, heading uncertainty) into a
:class:`online.decision.FitFigures` and turned into a candidate
:class:`Calibration` (with the magnetometer-to-accelerometer alignment when
there is accelerometer data). The robust refit of a cold start whose fit is
bad (:func:`robust_refit`) lives here too.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from . import accel_moments, decision, observability, plane, quadric
from .config import EstimatorConfig
from .extraction import calibration_from_ellipsoid, symmetric_sqrt
from .information import InformationState
from .types import Calibration, CalibrationError, Ellipsoid, FitModel, FitQuality


def fit_information(z: np.ndarray, z_data: np.ndarray, model: FitModel, rounds: int,
                    theta: np.ndarray | None = None) -> np.ndarray:
    """The information the coefficients are solved from: ``z`` (the total) with the
    noise bias of the data ``z_data`` removed (``rounds``), for the full ellipsoid only.

    The restricted models keep ``z``: their residual is systematic, and on a
    level drive the (ill-conditioned) correction moved the tilt-aided plane fit
    by degrees on 2 of 10 seeds."""
    if model is not FitModel.ELLIPSOID:
        return z
    zc, _ = quadric.debiased(z, z_data, rounds, theta)
    return zc


def residual_variance(z_data: np.ndarray, theta: np.ndarray, k: int) -> float:
    """Algebraic residual variance of ``theta`` (k coefficients) on the data."""
    v = np.append(theta, 1.0)
    cost = float(v @ z_data @ v)
    n_eff = float(z_data[quadric.I_ONE, quadric.I_ONE])
    return max(cost, 0.0) / max(n_eff - k, 1.0)


def least_squares_ellipsoid(info: InformationState, pos: int, model: FitModel,
                            rounds: int) -> Ellipsoid | None:
    """The model's least-squares ellipsoid of the information at ``pos`` (noise bias
    removed for the full ellipsoid, ``rounds``); None when there is none."""
    if info.x0 is None:
        return None
    z = info.total(pos)
    try:
        theta, _, _ = quadric.solve(fit_information(z, info.z, model, rounds), model)
    except np.linalg.LinAlgError:
        return None
    e, _ = quadric.ellipsoid_from_theta(theta, info.x0, info.scale)
    return e


def coefficient_covariance(info: InformationState, pos: int,
                           model: FitModel) -> np.ndarray | None:
    """Covariance (k, k) of the model's coefficients (normalised units) at ``pos``."""
    if info.x0 is None:
        return None
    try:
        theta, zff, _ = quadric.solve(info.total(pos), model)
    except np.linalg.LinAlgError:
        return None
    sigma2 = residual_variance(info.z, theta, zff.shape[0])
    return sigma2 * np.linalg.inv(zff)


class CandidateFitter:
    """Fits and measures candidates for one estimator (its output units and convention)."""

    def __init__(self, config: EstimatorConfig, field_strength: float | None, units: str,
                 convention: str, inclination_deg: float | None = None) -> None:
        self.config = config
        self.field_strength = field_strength
        self.units = units
        self.convention = convention
        #: the field's inclination (deg, positive down) when known (given, or the World
        #: Magnetic Model's at a configured location): the dip prior that pins an
        #: unobserved vertical offset (online.observability)
        self.inclination_deg = inclination_deg

    def best(self, info: InformationState, n_fit: int, coverage: float,
             pos: int) -> tuple[decision.FitFigures, Calibration | None]:
        """Fit the models the coverage allows, richest first; the first that passes wins.

        When none passes, the richest model's figures are returned, so its
        reason is the one reported; but a model refused as not observable wins
        over that (its message names the fix: tilt, or give the inclination).
        """
        first: tuple[decision.FitFigures, Calibration | None] | None = None
        unobserved: tuple[decision.FitFigures, Calibration | None] | None = None
        full_fit_error: float | None = None
        for model in self.allowed_models(info, coverage):
            cand = self.measure(info, n_fit, pos, model, coverage, full_fit_error)
            if model is FitModel.ELLIPSOID and cand.ellipsoid is not None:
                full_fit_error = cand.fit_error
            cal = self.calibration(info, cand)
            if decision.decide(self.config, cand, None, cal).replace_current:
                return cand, cal
            if first is None:
                first = (cand, cal)
            if unobserved is None and cand.not_observable:
                unobserved = (cand, cal)
        if unobserved is not None:
            return unobserved
        return first if first is not None else (decision.FitFigures(n_fit, None, coverage), None)

    def allowed_models(self, info: InformationState, coverage: float) -> list[FitModel]:
        """Models the coverage supports, richest first."""
        cfg = self.config
        models = []
        if coverage >= cfg.min_coverage_ellipsoid or info.z_prior is not None:
            models.append(FitModel.ELLIPSOID)
        if (
            info.coverage.azimuth_coverage(cfg.min_cell_samples) >= cfg.min_azimuth_coverage
            and self.level_turns(info.z)
        ):
            models.append(FitModel.PLANE)
        if coverage >= cfg.min_coverage_sphere:
            models.append(FitModel.SPHERE)
        return models

    def level_turns(self, z_data: np.ndarray) -> bool:
        """The samples lie near a plane normal to body z (the vehicle turns level).

        From the second moments of the used samples, so it does not depend on a
        centre estimate: the smallest standard deviation of the raw samples is at
        most ``max_plane_flatness`` of the largest, along a direction within
        ``max_plane_normal_tilt_deg`` of body z.
        """
        n, su, s2 = quadric.moments(z_data)
        if n <= 0:
            return False
        mean = su / n
        w, v = np.linalg.eigh(s2 / n - np.outer(mean, mean))
        if not w[-1] > 0:
            return False
        flat = math.sqrt(max(w[0], 0.0) / w[-1])
        tilt = math.degrees(math.acos(min(1.0, abs(float(v[2, 0])))))
        return flat <= self.config.max_plane_flatness and (
            tilt <= self.config.max_plane_normal_tilt_deg)

    def measure(self, info: InformationState, n_fit: int, pos: int, model: FitModel,
                coverage: float, full_fit_error: float | None) -> decision.FitFigures:
        """Fit one model to the information and measure its gate figures."""
        cfg = self.config
        figures = decision.FitFigures
        z = info.total(pos)
        if model is FitModel.PLANE:
            n, su, s2 = quadric.moments(info.z)
            z_spread = math.sqrt(max(s2[2, 2] / n - (su[2] / n) ** 2, 0.0))
            if z_spread < cfg.min_plane_z_spread:
                return figures(
                    n_fit, model, coverage, condition=math.inf,
                    no_excitation=f"vertical excitation {100 * z_spread:.2f} % of the field < "
                    f"{100 * cfg.min_plane_z_spread:.2f} % (the vehicle never tilts, so the z "
                    "offset is not observable)",
                )
        try:
            # zff, the information: condition and uncertainty
            theta, zff, _ = quadric.solve(z, model)
        except np.linalg.LinAlgError:
            return figures(n_fit, model, coverage, condition=math.inf)
        zc = fit_information(z, info.z, model, cfg.noise_bias_rounds, theta)
        if zc is not z:
            try:
                theta, _, _ = quadric.solve(zc, model)  # the coefficients: noise bias removed
            except np.linalg.LinAlgError:
                zc = z
        e, why, detail = quadric.check_ellipsoid(theta, info.x0, info.scale)
        if e is None:
            return figures(n_fit, model, coverage, not_ellipsoid=why,
                           not_ellipsoid_detail=detail)
        tilt_aided = False
        if model is FitModel.PLANE and info.accel_weight >= cfg.min_samples:
            aided = plane.tilt_aided_theta(zc, info.moments, theta)
            e_aided = None
            if aided is not None:
                e_aided, _ = quadric.ellipsoid_from_theta(aided, info.x0, info.scale)
            if e_aided is not None:
                theta, e, tilt_aided = aided, e_aided, True
        # observability: the weakest offset/radius combination; a vertical one is
        # pinned by the dip prior when the inclination is known, else refused
        obs = observability.analyse(theta, zff, float(z[quadric.I_ONE, quadric.I_ONE]), model)
        basis = quadric.subspace(model)
        dip_prior = False
        if obs is not None and obs.excitation < cfg.min_offset_excitation:
            pinned = None
            if self.inclination_deg is not None and model is not FitModel.ELLIPSOID and (
                    obs.vertical):
                pinned = self._pin_by_dip(info, zc, theta, model)
            if pinned is None:
                return figures(n_fit, model, coverage, condition=math.inf,
                               not_observable=self._not_observable_text(obs, model))
            theta, zff, basis, e = pinned
            dip_prior, tilt_aided = True, False
        d = 1.0 / np.sqrt(np.diag(zff))
        eig = np.linalg.eigvalsh(zff * d[:, None] * d[None, :])
        condition = float(eig[-1] / eig[0]) if eig[0] > 0 else math.inf
        sigma2 = residual_variance(info.z, theta, zff.shape[0])
        a, b, c = quadric.theta_to_quadric(theta)
        cu = -np.linalg.solve(a, b)
        rho2 = float(cu @ a @ cu - c)
        fit_error = math.sqrt(sigma2) / (2.0 * rho2)
        unc = self.heading_uncertainty(theta, zff, sigma2, model, basis)
        if model is not FitModel.ELLIPSOID:
            # what the restricted model cannot explain (beyond the full model's
            # residual, i.e. the noise) turns into heading error of about the same
            # size in radians
            floor = 0.0 if full_fit_error is None else full_fit_error
            model_error = math.sqrt(max(fit_error * fit_error - floor * floor, 0.0))
            unc = math.hypot(unc, cfg.restricted_model_error_factor * math.degrees(model_error))
        validity = None
        if model is not FitModel.ELLIPSOID:
            # a restricted model is valid near the attitudes it was fitted on
            validity = (info.max_tilt_deg if info.accel_weight >= cfg.min_samples
                        and info.max_tilt_deg is not None
                        else observability.tilt_from_field(info.z, theta))
        return figures(
            n_fit, model, coverage, ellipsoid=e, condition=condition,
            fit_error=fit_error, heading_uncertainty_deg=unc, tilt_aided=tilt_aided,
            observability=obs, dip_prior=dip_prior, validity_tilt_deg=validity,
        )

    def _pin_by_dip(self, info: InformationState, zc: np.ndarray, theta: np.ndarray,
                    model: FitModel
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, object] | None:
        """Solve ``model`` again with the centre's z set by the dip prior (the known
        inclination, a level vehicle) and the nominal z scale: (theta, reduced
        information, its basis, ellipsoid), or None when it cannot be done.

        The z scale stays nominal (A_zz = 1, as the plane model's), even with an
        accelerometer: the tilts of a level drive determine it to no better than
        +-6-15 % (a regression of the dip on them, errors in variables corrected with
        the true noise, on a perfect sensor), against an exact nominal scale on
        such a sensor. With the nominal scale the pinned offset is the effective one
        that makes the level field right (c_z = V at level); a z scale off by k moves
        c_z by k H sin(tilt), small within the tilt seen (the record's validity)."""
        zff = None
        for _ in range(3):  # the horizontal radius moves a little with the centre z
            moments = info.moments if info.accel_weight >= self.config.min_samples else None
            cz = observability.dip_pinned_centre_z(info.z, theta, self.inclination_deg,
                                                   moments)
            if cz is None:
                return None
            try:
                theta, zff = observability.solve_with_centre_z(zc, model, cz)
            except np.linalg.LinAlgError:
                return None
        e, _ = quadric.ellipsoid_from_theta(theta, info.x0, info.scale)
        if e is None or zff is None:
            return None
        s = quadric.subspace(model)
        keep = [i for i in range(s.shape[1]) if s[7, i] == 0.0]  # all but the r column
        return theta, zff, s[:, keep], e

    def _not_observable_text(self, obs: observability.Observability, model: FitModel) -> str:
        """Why a fit is refused as not observable, with the fix."""
        what = ("vertical axis not excited" if obs.vertical
                else "an offset direction not excited")
        fix = ("tilt the sensor, or give the field strength and inclination / a location"
               if obs.vertical and model is not FitModel.ELLIPSOID
               else "turn the sensor through more directions")
        return (f"{what} ({obs.names} trade off: excitation {100 * obs.excitation:.2f} % < "
                f"{100 * self.config.min_offset_excitation:.2f} % of the field): {fix}")

    def heading_uncertainty(
        self, theta: np.ndarray, zff: np.ndarray, sigma2: float, model: FitModel,
        basis: np.ndarray | None = None,
    ) -> float:
        """1-sigma heading error (deg) left by the fit's coefficient uncertainty.

        Linear propagation along the principal axes of the coefficient covariance
        (one-sigma steps), evaluated for a level vehicle at ``uncertainty_headings``
        headings in a field of the configured reference inclination (the known
        inclination when one is given). ``basis`` (9, k): the coefficients ``zff`` is
        the information of (default: the model's subspace).
        """
        cov = sigma2 * np.linalg.inv(zff)
        w, v = np.linalg.eigh(0.5 * (cov + cov.T))
        s = quadric.subspace(model) if basis is None else basis
        steps = s @ (v * np.sqrt(np.clip(w, 0.0, None)))
        maps = unit_maps(np.vstack([theta, theta + steps.T]))
        if maps is None:
            return math.inf
        centres, ws = maps
        inc = math.radians(self.config.reference_inclination_deg
                           if self.inclination_deg is None else self.inclination_deg)
        k = self.config.uncertainty_headings
        psi = np.linspace(0.0, 2 * math.pi, k, endpoint=False)
        c = np.column_stack(
            [math.cos(inc) * np.cos(psi), -math.cos(inc) * np.sin(psi), np.full(k, math.sin(inc))]
        )
        pts = centres[0] + np.linalg.solve(ws[0], c.T).T
        cp = np.einsum("kij,knj->kni", ws[1:], pts[None, :, :] - centres[1:, None, :])
        d = np.arctan2(-cp[..., 1], cp[..., 0]) - psi
        d = (d + math.pi) % (2 * math.pi) - math.pi
        return float(math.degrees(math.sqrt(np.mean(np.sum(d * d, axis=0)))))

    def calibration(self, info: InformationState,
                    cand: decision.FitFigures) -> Calibration | None:
        """The candidate calibration of a measured fit (None when it has none)."""
        if cand.ellipsoid is None:
            return None
        quality = FitQuality(
            samples=int(cand.samples_used),
            coverage=float(cand.coverage),
            fit_error=float(cand.fit_error),
            condition=float(cand.condition),
            positive_definite=True,
        )
        try:
            cal = calibration_from_ellipsoid(
                cand.ellipsoid, quality, field_strength=self.field_strength,
                units=self.units, convention=self.convention, model=cand.model,
                heading_uncertainty_deg=cand.heading_uncertainty_deg,
            )
        except CalibrationError:
            return None
        extra: dict = {}
        if cand.model is FitModel.PLANE:
            extra["plane_z_row"] = "accelerometer" if cand.tilt_aided else "nominal"
        if cand.validity_tilt_deg is not None:
            extra["validity"] = {"max_tilt_deg": round(float(cand.validity_tilt_deg), 2)}
        if cand.observability is not None and cand.model is not FitModel.ELLIPSOID:
            # restricted models only: there the weakest combination is what limits them
            obs = cand.observability
            extra["observability"] = {
                "excitation": float(obs.excitation), "weakest": obs.names,
                "vertical_offset": ("inclination prior" if cand.dip_prior
                                    else "observed"),
            }
            if cand.dip_prior:
                extra["observability"]["inclination_deg"] = float(self.inclination_deg)
        cal = self._with_alignment(info, cal, extra)
        return replace(cal, extra={**cal.extra, **extra})

    def _with_alignment(self, info: InformationState, cal: Calibration,
                        extra: dict) -> Calibration:
        """Estimate the magnetometer-to-accelerometer rotation (when there is accel data)."""
        cfg = self.config
        if cfg.alignment_prior_deg <= 0 or info.accel_weight < cfg.min_samples:
            return cal
        w = cal.matrix / cal.field_strength * info.scale  # unit field, normalised u
        k = cal.matrix / cal.field_strength @ (cal.offset - info.x0)
        al = accel_moments.alignment(info.moments, w, k, prior_sigma_deg=cfg.alignment_prior_deg)
        if al is None:
            return cal
        angle = float(np.linalg.norm(al.rotvec_deg))
        record = {"rotation_deg": list(al.rotvec_deg), "sigma_deg": list(al.sigma_deg),
                  "samples": int(al.samples), "dip_deg": al.dip_deg,
                  "source": "accelerometer (constant vertical field)"}
        if angle > cfg.max_misalignment_deg:
            record["refused"] = (f"misalignment {angle:.1f} deg > "
                                 f"{cfg.max_misalignment_deg:.1f} deg: check the mount setting")
            extra["alignment"] = record
            return cal
        extra["alignment"] = record
        # tilt error of the alignment turns into heading error ~ tan(inclination)
        tilt_sigma = math.hypot(al.sigma_deg[0], al.sigma_deg[1]) / math.sqrt(2.0)
        tan_inc = math.tan(math.radians(cfg.reference_inclination_deg))
        unc = cal.heading_uncertainty_deg
        if unc is not None:
            unc = math.hypot(unc, tilt_sigma * tan_inc)
        return replace(cal, alignment=al.matrix, heading_uncertainty_deg=unc)


def unit_maps(thetas: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Centres (K, 3) and W (K, 3, 3), normalised units, |W (u - c)| = 1 on each quadric.

    None when any of the K quadrics is not an ellipsoid.
    """
    d = thetas
    k = d.shape[0]
    a = np.empty((k, 3, 3))
    a[:, 0, 0], a[:, 1, 1] = 1.0 + d[:, 0], 1.0 + d[:, 1]
    a[:, 2, 2] = 1.0 - d[:, 0] - d[:, 1]
    a[:, 0, 1] = a[:, 1, 0] = d[:, 2]
    a[:, 0, 2] = a[:, 2, 0] = d[:, 3]
    a[:, 1, 2] = a[:, 2, 1] = d[:, 4]
    w, v = np.linalg.eigh(a)
    if not np.all(w > 0):
        return None
    cu = -np.linalg.solve(a, d[:, 5:8, None])[..., 0]
    rho2 = np.einsum("ki,kij,kj->k", cu, a, cu) - d[:, 8]
    if not np.all(rho2 > 0):
        return None
    ws = np.einsum("kij,kj,klj->kil", v, np.sqrt(w / rho2[:, None]), v)
    return cu, ws


def robust_refit(pts: np.ndarray, x0: np.ndarray, scale: float,
                 cfg: EstimatorConfig) -> tuple[Ellipsoid, np.ndarray] | None:
    """Trimmed least squares of samples ``pts`` (N, 3): (ellipsoid, inlier mask).

    Ellipsoid, else sphere; samples beyond ``reseed_residual_factor`` x the
    median residual (never below ``reseed_residual_floor``) dropped, for
    ``reseed_rounds`` rounds. None when no fit is found, when fewer than half
    the samples (or ``min_samples // 2``) remain, or when the inliers are no
    shell either (RMS residual above ``max_fit_error``: a stationary sensor).
    """
    keep = np.ones(pts.shape[0], dtype=bool)
    e = None
    for _ in range(cfg.reseed_rounds):
        u = (pts[keep] - x0) / scale
        p = quadric.design(u)
        e = None
        for model in (FitModel.ELLIPSOID, FitModel.SPHERE):
            try:
                theta, _, _ = quadric.solve(p.T @ p, model)
            except np.linalg.LinAlgError:
                continue
            e, _ = quadric.ellipsoid_from_theta(theta, x0, scale)
            if e is not None:
                break
        if e is None:
            return None
        w = symmetric_sqrt(e.shape)
        res = np.abs(np.linalg.norm((pts - e.center) @ w.T, axis=1) - 1.0)
        keep = res <= max(cfg.reseed_residual_factor * float(np.median(res[keep])),
                          cfg.reseed_residual_floor)
    n_keep = np.count_nonzero(keep)
    if e is None or n_keep < max(cfg.min_samples // 2, pts.shape[0] // 2):
        return None
    if float(np.sqrt(np.mean(res[keep] ** 2))) > cfg.max_fit_error:
        return None  # not a shell even without the outliers (a stationary sensor)
    return e, keep


__all__ = ["CandidateFitter", "coefficient_covariance", "fit_information",
           "least_squares_ellipsoid", "residual_variance", "robust_refit", "unit_maps"]
