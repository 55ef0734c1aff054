"""The identity surface of a fit: the measured face above the mouth, as heights over the mean face.

A model with 20 identity components cannot follow a real face closely, and on real Kinect v2
frames its fitted coefficients moved between frames of one person about as much as they differ
between people (rank-1 83 % on kinect2-faces). The scan itself holds more: where the fitted face
meets the scan, the scan's offset along the fitted surface's normal is detail the model could not
express. The identity surface adds that detail to the fitted *neutral* face (the expression the
model fitted taken out), and measures the result against the model's mean face along the mean
face's normals, averaged over cells of CELL_MM x CELL_MM (in the model's x, y, from its nose tip)
of the inner face's vertices above BELOW_NOSE_MM under the nose tip (mouth and jaw move with
expression; the nose, eyes, brows and forehead hardly do). One number per cell, in mm.

Where the scan is not seen (a hole or a depth edge, the far side of a turned face, more than
MAX_GAP_MM away along the vertex's camera ray) a vertex keeps the fitted surface's offset: the cell then leans on the
model, never on a guess. The detail is clipped at MAX_DETAIL_MM, so that what lies in front of
the face (a fringe, glasses, a hand) moves a cell a little, not by its own thickness.

Heights change with the fit's pose as well as with the face: a pose a few degrees off (a head
pitched by 25-35 deg, where the fit's pose and the forehead's slope trade against each other) tilts
every height about the nose. So the surface is measured modulo a small rigid motion: the part of
the cells' heights that a rotation and a translation of the mean face would make (`rigid_motion`,
6 of the 104 directions) is taken out. On kinect2-faces, real frames at 25-35 deg of pitch were
most of the falsely rejected ones; with the rigid part out, detection at 5 % false acceptance
(DIR) rose 58.4 -> 73.7 % and the strangers rejected 74.6 -> 87.1 % (rank-1 97.3 -> 97.5 %).

Measured on kinect2-faces (BENCHMARKS.md "Recognition", session 14): the whitened classifier
names 97.6 % of the frames right from the identity surface, 83.5 % from the coefficients.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..depth import DepthMap
from ..mesh import VertexNormals
from ..models import MorphableModel
from ..pose import MODEL_TO_CAMERA, Pose
from .surface import ScanSurface

# Bump when the definition below changes: a gallery records it and refuses surfaces of another.
SURFACE_VERSION = 2  # 2: the rigid part taken out
CELL_MM = 10.0          # cell side: 28 vertices in the mean (median 16; a few edge cells hold 1-5)
BELOW_NOSE_MM = 15.0    # cells start this far under the nose tip: the mouth is left out
MAX_GAP_MM = 10.0       # along the camera ray: farther, the pixel is something else (hair, a hand)
MIN_FACING = 0.2        # a vertex whose normal turns further from its view ray is not seen
# The detail counts up to this far off the fitted face: what a person's face has beyond the
# model's span is a few mm, a fringe, glasses or a hand is more. Measured (9 simulated people in
# hard scenes, 20 components): unclipped, 46 % of strangers' scans were rejected, clipped at 3 mm
# 87 % (by coefficients 92 %); on kinect2-faces rank-1 98.1 -> 97.4 %, strangers 38 -> 48 %
# (session 8, nearest-pixel depth and the distance gate of the time).
MAX_DETAIL_MM = 3.0


def recorded_version(value) -> int:
    """The surface version a gallery, table or JSON recorded; one that recorded none (None,
    NaN: written before versions were) holds version 1."""
    return 1 if value is None or value != value else int(value)


@dataclass(frozen=True, eq=False)
class SurfaceLayout:
    """Which vertices the identity surface uses and the cell of each, for one model."""

    vertices: np.ndarray      # (m,) vertex indices
    cells: np.ndarray         # (m,) cell number of each, 0..n_cells-1
    n_cells: int
    mean: np.ndarray          # (m, 3) the mean face at those vertices
    mean_normals: np.ndarray  # (m, 3) its unit normals
    around: np.ndarray        # (a,) the vertices of every triangle that touches one of them
    at: np.ndarray            # (m,) where each of `vertices` is in `around`
    normals: VertexNormals    # of those triangles, on `around`: the whole mesh's normals at `at`
                              # (the rim of `around` misses some of its triangles)
    without_rigid: np.ndarray  # (n_cells, n_cells) projection off the heights a rigid motion makes
    space: np.ndarray          # (n_cells, n_cells - 6) orthonormal basis of what it leaves

    def cell_heights(self, heights: np.ndarray) -> np.ndarray:
        """Per-vertex heights (m,) or (m, j) -> the identity surface's cells (n_cells,) or
        (n_cells, j): cell means, the rigid part taken out."""
        means = _cell_means(self.cells, self.n_cells, heights.reshape(len(heights), -1))
        return (self.without_rigid @ means).reshape((self.n_cells,) + heights.shape[1:])


@lru_cache(maxsize=4)
def surface_layout(model: MorphableModel) -> SurfaceLayout:
    """The cells of `model`'s inner face above the mouth (models are compared by identity: a
    gallery holds fits of one model, whose fingerprint it checks)."""
    tip = model.mean[model.nose_tip]
    rel = model.mean - tip
    use = np.flatnonzero(model.regions["inner_face"] & (rel[:, 1] > -BELOW_NOSE_MM))
    # The fitted instance is needed only on the triangles around the cells' vertices (their
    # normals are the whole mesh's there: the same triangles, in the same order).
    touching = model.triangles[np.isin(model.triangles, use).any(axis=1)]
    around = np.unique(touching)
    normals = VertexNormals(np.searchsorted(around, touching), len(around))
    at = np.searchsorted(around, use)
    key = np.floor(rel[use, :2] / CELL_MM).astype(np.int64)
    _, cells = np.unique(key, axis=0, return_inverse=True)
    cells = cells.ravel()
    n_cells = int(cells.max()) + 1 if len(use) else 0
    mean_normals = normals(model.mean[around])[at]
    rigid = rigid_motion(rel[use], mean_normals, cells, n_cells)
    without_rigid = np.eye(n_cells) - rigid @ np.linalg.pinv(rigid) if n_cells else np.eye(0)
    values, vectors = np.linalg.eigh(without_rigid)
    return SurfaceLayout(vertices=use, cells=cells, n_cells=n_cells, mean=model.mean[use],
                         mean_normals=mean_normals, around=around, at=at, normals=normals,
                         without_rigid=without_rigid,
                         space=vectors[:, values > 0.5])


def rigid_motion(points: np.ndarray, normals: np.ndarray, cells: np.ndarray, n_cells: int) -> np.ndarray:
    """(n_cells, 6): how the cells' mean heights change when the surface turns a little about
    each axis (per radian, about the nose tip: `points` are relative to it) and moves along each
    (per mm): a point p with normal n rises by n . (w x p + t)."""
    turns = np.stack([np.sum(normals * np.cross(axis, points), axis=1) for axis in np.eye(3)], axis=1)
    return _cell_means(cells, n_cells, np.concatenate([turns, normals], axis=1))


def _cell_means(cells: np.ndarray, n_cells: int, values: np.ndarray) -> np.ndarray:
    """(m, j) per-vertex values -> (n_cells, j) their means per cell."""
    counts = np.maximum(np.bincount(cells, minlength=n_cells), 1)
    return np.stack([np.bincount(cells, values[:, j], n_cells) for j in range(values.shape[1])],
                    axis=1) / counts[:, None]


def identity_surface(scan: DepthMap | ScanSurface, model: MorphableModel, pose: Pose, alpha,
                     beta=None) -> np.ndarray:
    """(n_cells,) mm: the measured face's height over the mean face per cell (see the module).
    `scan` is the face region, or its ScanSurface (the fit's own, already built)."""
    surface = scan if isinstance(scan, ScanSurface) else ScanSurface(scan)
    layout = surface_layout(model)
    idx = layout.vertices
    alpha = np.asarray(alpha, float)
    beta = np.zeros(0) if beta is None else np.asarray(beta, float)
    neutral = model.instance(alpha, vertices=idx)
    fitted_around = model.instance(alpha, beta if len(beta) else None, vertices=layout.around)
    fitted = fitted_around[layout.at]
    n = layout.normals(fitted_around)[layout.at]
    camera = pose.apply(fitted)
    rays = camera / np.maximum(np.linalg.norm(camera, axis=1, keepdims=True), 1e-9)
    facing = np.sum((n @ (pose.rotation @ MODEL_TO_CAMERA).T) * rays, axis=1) < -MIN_FACING
    # the scan's depth interpolated at the vertex's sub-pixel projection, on its own ray (as the
    # Gauss-Newton fit pairs them); no partner across holes and depth edges
    found, observed, _ = surface.lookup(camera)
    seen = found & facing & (np.abs(observed[:, 2] - camera[:, 2]) < MAX_GAP_MM)
    in_model = np.linalg.solve(pose.linear, (observed - np.asarray(pose.translation_mm)).T).T
    detail = np.where(seen, np.clip(np.sum(n * (in_model - fitted), axis=1), -MAX_DETAIL_MM,
                                    MAX_DETAIL_MM), 0.0)
    measured = neutral + detail[:, None] * n
    return layout.cell_heights(np.sum(layout.mean_normals * (measured - layout.mean), axis=1))


def surface_population_covariance(model: MorphableModel) -> np.ndarray:
    """(n_cells, n_cells) mm^2: the covariance of identity surfaces over the model's population
    (every component N(0, 1)): the surface is linear in the coefficients, so it is H H^T with H
    the cells' heights per component at one sigma. Recognition's gate weighs how unusual a face
    is for the population by it (recognition/openset.py)."""
    layout = surface_layout(model)
    block = model.component_block(model.n_components, layout.vertices) * model.sigma
    heights = layout.cell_heights(np.einsum("mi,mik->mk", layout.mean_normals, block))
    return heights @ heights.T
