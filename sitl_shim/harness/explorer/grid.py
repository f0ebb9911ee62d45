"""The planning grid: a 2-D plan-view raster of the map's flight band (paper §IV.D, 2.5-D).

Cell states: ``UNKNOWN`` (-1), ``FREE`` (0), ``OCCUPIED`` (1), as OctoMap's labels. Cell
(i, j) covers x in [x0 + i res, x0 + (i + 1) res), y likewise, in the core frame (x north,
y west, z up; metres). Pure geometry, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

UNKNOWN = -1
FREE = 0
OCCUPIED = 1


@dataclass(frozen=True)
class GridGeometry:
    """Where a (ni, nj) plan raster of ``resolution_m`` cells lies in the core x/y plane."""

    origin_m: tuple[float, float]
    resolution_m: float
    shape: tuple[int, int]

    @classmethod
    def covering(cls, lo_m, hi_m, resolution_m: float) -> GridGeometry:
        """The raster whose cells cover the core-frame box lo_m..hi_m (x, y)."""
        lo = np.asarray(lo_m, dtype=np.float64)[:2]
        hi = np.asarray(hi_m, dtype=np.float64)[:2]
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
            raise ValueError(f"bad grid box {lo_m} .. {hi_m}")
        if not (np.isfinite(resolution_m) and 0.01 <= resolution_m <= 5.0):
            raise ValueError(f"resolution_m = {resolution_m!r}: accepted [0.01, 5] m")
        n = np.ceil((hi - lo) / resolution_m).astype(np.int64)
        return cls((float(lo[0]), float(lo[1])), float(resolution_m), (int(n[0]), int(n[1])))

    def cell_of(self, xy_m) -> np.ndarray:
        """Integer cell indices (..., 2) of core-frame points (..., >= 2); may lie outside."""
        p = np.asarray(xy_m, dtype=np.float64)[..., :2]
        return np.floor((p - np.asarray(self.origin_m)) / self.resolution_m).astype(np.int64)

    def centre_of(self, ij) -> np.ndarray:
        """Core-frame x/y (..., 2) of cell centres."""
        ij = np.asarray(ij, dtype=np.float64)
        return np.asarray(self.origin_m) + (ij + 0.5) * self.resolution_m

    def inside(self, ij) -> np.ndarray:
        ij = np.asarray(ij)
        return (
            (ij[..., 0] >= 0)
            & (ij[..., 0] < self.shape[0])
            & (ij[..., 1] >= 0)
            & (ij[..., 1] < self.shape[1])
        )

    def all_centres(self) -> np.ndarray:
        """Centres (ni * nj, 2) of every cell, row-major (i slow, j fast)."""
        ii, jj = np.meshgrid(np.arange(self.shape[0]), np.arange(self.shape[1]), indexing="ij")
        return self.centre_of(np.stack([ii.ravel(), jj.ravel()], axis=1))


def combine_layers(labels: np.ndarray) -> np.ndarray:
    """Layers (L, ...) of OctoMap labels -> one plan label (the 2.5-D rule): occupied if any
    layer is occupied, else free if any layer is free, else unknown.

    Why "any" both ways: a VLP-16's beams are 2 degrees apart with none at 0, so a 0.2 m layer
    at the sensor's height is crossed only within ~5.7 m (the +-1 degree beams), the next
    layer up from 1.9 m to 17 m, and so on; one layer alone would see a wall only where a beam
    happens to cross that layer's cells, and free space only in rings. Over the band together
    a wall is a closed line and free space is continuous. An obstacle hidden in a layer the
    beams have not crossed yet shows up once they do (and the guard flies on the cloud)."""
    labels = np.asarray(labels)
    out = np.full(labels.shape[1:], UNKNOWN, dtype=np.int8)
    out[np.any(labels == FREE, axis=0)] = FREE
    out[np.any(labels == OCCUPIED, axis=0)] = OCCUPIED
    return out
