"""The explorer's map: an OctoMap (pyoctomap) built from the clouds (paper §IV.D).

"Octomap uses point cloud data to construct a map that is stored in an octree. When a point
cloud ray passes through a voxel for the first time it is added to the map, and afterwards an
estimated occupancy probability p is maintained." Each cloud goes in with its sensor origin
(``OcTree.insertPointCloud``: every ray marks the cells it passes free, its end occupied).

The planner reads the octree through a 2.5-D plan raster (:mod:`.grid`): each plan cell is
OctoMap's label at ``layers_m`` heights (the flight band; default 1.1 to 1.9 m above the
start's floor every 0.2 m, i.e. the vehicle's body + hard margin around the 1.5 m flight
height in a cave about 3 m high), combined by :func:`.grid.combine_layers` (occupied if any
layer is, else free if any layer is). The raster is refreshed
lazily: only the cells in the box touched since the last read are queried
(``OcTree.getLabels``; measured ~0.6 us a cell), when the planner asks for it.

Measured here (pyoctomap 1.2.2, 0.2 m): inserting 5 000 points with their rays ~13 ms,
36 000 points ~76 ms; so only the points new since the previous cloud are inserted (see
:class:`~sitl_shim.harness.explorer.explorer.FrontierExplorer.observe`).
"""

from __future__ import annotations

import numpy as np

from sitl_shim.harness.explorer.grid import UNKNOWN, GridGeometry, combine_layers

try:  # pragma: no cover - exercised whenever the sim extra is installed
    import pyoctomap
except ImportError:  # pragma: no cover
    pyoctomap = None


class OccupancyMap:
    """An OcTree of ``resolution_m`` plus its 2.5-D plan raster over ``lo_m``..``hi_m``."""

    def __init__(
        self,
        lo_m,
        hi_m,
        *,
        resolution_m: float = 0.2,
        layers_m=(1.1, 1.3, 1.5, 1.7, 1.9),
        max_range_m: float = 12.0,
    ):
        if pyoctomap is None:
            raise RuntimeError("the explorer's map needs pyoctomap (pip install '.[sim]')")
        self.geometry = GridGeometry.covering(lo_m, hi_m, resolution_m)
        self.resolution_m = float(resolution_m)
        self.layers_m = np.asarray(layers_m, dtype=np.float64).reshape(-1)
        if len(self.layers_m) == 0 or not np.all(np.isfinite(self.layers_m)):
            raise ValueError(f"layers_m must be finite heights, got {layers_m!r}")
        self.max_range_m = float(max_range_m)
        self.tree = pyoctomap.OcTree(self.resolution_m)
        self.labels = np.full(self.geometry.shape, UNKNOWN, dtype=np.int8)
        self._dirty: tuple[np.ndarray, np.ndarray] | None = None
        self.points_inserted = 0
        self.clouds_inserted = 0

    def insert(self, points_m: np.ndarray, origin_m) -> int:
        """Cast the rays origin -> each finite point within ``max_range_m``; return how many
        went in. Non-finite points, a non-finite origin or an empty cloud insert nothing."""
        origin = np.asarray(origin_m, dtype=np.float64).reshape(-1)
        pts = np.asarray(points_m, dtype=np.float64)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            return 0
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
            return 0
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        pts = pts[np.sum((pts - origin) ** 2, axis=1) <= self.max_range_m**2]
        if len(pts) == 0:
            return 0
        self.tree.insertPointCloud(
            np.ascontiguousarray(pts), np.ascontiguousarray(origin), max_range=self.max_range_m
        )
        lo = np.minimum(pts.min(axis=0), origin)
        hi = np.maximum(pts.max(axis=0), origin)
        if self._dirty is None:
            self._dirty = (lo, hi)
        else:
            self._dirty = (np.minimum(self._dirty[0], lo), np.maximum(self._dirty[1], hi))
        self.points_inserted += len(pts)
        self.clouds_inserted += 1
        return len(pts)

    def labels_at(self, points_m: np.ndarray) -> np.ndarray:
        """OctoMap's labels (-1 unknown, 0 free, 1 occupied) at core-frame points (N, 3)."""
        pts = np.ascontiguousarray(np.asarray(points_m, dtype=np.float64).reshape(-1, 3))
        if len(pts) == 0:
            return np.zeros(0, dtype=np.int8)
        return np.asarray(self.tree.getLabels(pts), dtype=np.int8)

    def plan_labels(self) -> np.ndarray:
        """The 2.5-D raster, brought up to date with everything inserted so far."""
        if self._dirty is None:
            return self.labels
        lo, hi = self._dirty
        self._dirty = None
        g = self.geometry
        c0 = np.clip(g.cell_of(lo - self.resolution_m), 0, np.array(g.shape) - 1)
        c1 = np.clip(g.cell_of(hi + self.resolution_m), 0, np.array(g.shape) - 1)
        ii, jj = np.meshgrid(
            np.arange(c0[0], c1[0] + 1), np.arange(c0[1], c1[1] + 1), indexing="ij"
        )
        xy = g.centre_of(np.stack([ii.ravel(), jj.ravel()], axis=1))
        layers = []
        for z in self.layers_m:
            q = np.column_stack([xy, np.full(len(xy), z)])
            layers.append(self.labels_at(q).reshape(ii.shape))
        self.labels[c0[0] : c1[0] + 1, c0[1] : c1[1] + 1] = combine_layers(np.stack(layers))
        return self.labels

    def known_fraction(self, points_m: np.ndarray) -> float:
        """Share of the points (N, 3) whose cell the octree knows (free or occupied)."""
        labels = self.labels_at(points_m)
        return float(np.count_nonzero(labels != UNKNOWN) / len(labels)) if len(labels) else 0.0
