"""Sphere coverage: which directions of the field (about the current centre) hold data.

Directions are binned on an equal-area latitude-longitude grid: equal steps in
z = cos(colatitude) give equal areas. The coarse grid used for the coverage
figure has 8 bands x 10 sectors = 80 cells (like a geodesic completion mask). A
finer grid of 16 x 20 cells keeps, per cell, the weight and the sum of the raw
samples that fell there, so when the centre estimate moves, the data can be
re-binned from those cell means without storing every sample.
"""

from __future__ import annotations

import numpy as np

COARSE_BANDS, COARSE_SECTORS = 8, 10
FINE_BANDS, FINE_SECTORS = 16, 20
AZIMUTH_SECTORS = 12
N_COARSE = COARSE_BANDS * COARSE_SECTORS


def cell_index(directions: np.ndarray, bands: int, sectors: int) -> np.ndarray:
    """Equal-area cell index of each direction (N, 3); zero vectors go to cell 0."""
    d = np.asarray(directions, dtype=float).reshape(-1, 3)
    norm = np.sqrt(np.einsum("ij,ij->i", d, d))  # (on the per-block path: in place, no
    norm[norm == 0] = 1.0                          # temporaries beyond these few)
    band = ((d[:, 2] / norm + 1.0) * (0.5 * bands)).astype(np.intp)
    np.clip(band, 0, bands - 1, out=band)  # |z| may exceed 1 by rounding
    sector = ((np.arctan2(d[:, 1], d[:, 0]) + np.pi) * (sectors / (2 * np.pi))).astype(np.intp)
    np.minimum(sector, sectors - 1, out=sector)
    band *= sectors
    band += sector
    return band


class CoverageMap:
    """Weights of data per direction cell, relative to a movable centre (raw units)."""

    def __init__(self, center: np.ndarray) -> None:
        self.center = np.asarray(center, dtype=float).copy()
        n = FINE_BANDS * FINE_SECTORS
        self._weight = np.zeros(n)
        self._sum = np.zeros((n, 3))

    def add(self, raw: np.ndarray, weights: np.ndarray | None = None) -> None:
        """Add samples (N, 3) raw units with optional weights (N,)."""
        raw = np.asarray(raw, dtype=float).reshape(-1, 3)
        if raw.shape[0] == 0:
            return
        n = self._weight.shape[0]
        idx = cell_index(raw - self.center, FINE_BANDS, FINE_SECTORS)
        if weights is None:
            self._weight += np.bincount(idx, minlength=n)
            for k in range(3):
                self._sum[:, k] += np.bincount(idx, weights=raw[:, k], minlength=n)
        else:
            w = np.asarray(weights, dtype=float)
            self._weight += np.bincount(idx, weights=w, minlength=n)
            for k in range(3):
                self._sum[:, k] += np.bincount(idx, weights=raw[:, k] * w, minlength=n)

    def decay(self, factor: float) -> None:
        """Multiply every weight by ``factor`` (forgetting)."""
        self._weight *= factor
        self._sum *= factor

    def recenter(self, center: np.ndarray) -> None:
        """Re-bin the cell means about a new centre."""
        means, w = self._means()
        self.center = np.asarray(center, dtype=float).copy()
        self._weight[:] = 0.0
        self._sum[:] = 0.0
        self.add(means, w)

    def means(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean raw sample (K, 3) and weight (K,) of every occupied fine cell."""
        return self._means()

    def _means(self) -> tuple[np.ndarray, np.ndarray]:
        keep = self._weight > 0
        w = self._weight[keep]
        return self._sum[keep] / w[:, None], w

    def coarse_weights(self) -> np.ndarray:
        """Weight per coarse cell (80,)."""
        means, w = self._means()
        out = np.zeros(N_COARSE)
        if w.size:
            np.add.at(out, cell_index(means - self.center, COARSE_BANDS, COARSE_SECTORS), w)
        return out

    def coverage(self, min_cell: float) -> float:
        """Fraction of the 80 coarse cells holding at least ``min_cell`` samples."""
        return float(np.mean(self.coarse_weights() >= min_cell))

    def azimuth_coverage(self, min_cell: float) -> float:
        """Fraction of the 12 azimuth sectors (about body z) holding data."""
        means, w = self._means()
        d = means - self.center
        sector = ((np.arctan2(d[:, 1], d[:, 0]) + np.pi) / (2 * np.pi) * AZIMUTH_SECTORS)
        sector = np.minimum(sector.astype(int), AZIMUTH_SECTORS - 1)
        per = np.zeros(AZIMUTH_SECTORS)
        np.add.at(per, sector, w)
        return float(np.mean(per >= min_cell))
