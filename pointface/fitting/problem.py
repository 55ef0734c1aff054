"""The fitting problem: a prepared scan and model crop, and the thesis's error of a candidate.

Thesis chapter 5: the model instance is rendered as a depth map in the scan's camera and compared
pixel by pixel with the scan: the sum of absolute differences (Delta_abs), the relative error per
pixel (delta_r, eq. 5.1 with the depth band's range in place of 255 grey levels) and the RMSE.
"""
from __future__ import annotations

from functools import cached_property, lru_cache

import numpy as np

from ..camera import backproject
from ..depth import DepthMap
from ..errors import ReferencePointError
from ..mesh import VertexNormals
from ..models import MorphableModel
from ..pose import Pose
from ..render import DepthRenderer, mesh_scene
from .result import FitOptions
from .surface import ScanSurface


class FitProblem:
    """Scan pixels and the renderer, built once per fit, and the model's fixed crop (thesis 4.6),
    built once per model and size (`_crop_layout`)."""

    def __init__(self, scan: DepthMap, model: MorphableModel, options: FitOptions, range_mm: float):
        self.scan = scan
        self.model = model
        self.options = options
        self.range_mm = float(range_mm)
        from .result import default_components

        wanted = default_components(options.method) if options.components is None else options.components
        self.components = min(int(wanted), model.n_components)
        self.n_expressions = model.n_expressions if options.expression else 0
        (self.crop, self.triangles, self.vertex_normals, self.mean, self.shape_block,
         self.expression_block) = _crop_layout(model, self.components, self.n_expressions)
        v, u = np.nonzero(scan.valid)
        self.u, self.v = u, v
        self.scan_depth = scan.depth_mm[v, u]
        self.renderer = DepthRenderer(scan.intrinsics, u, v)
        self.landmark_index, self.landmark_targets = self._landmarks(options.landmarks_px)
        self._last_scene = None

    @cached_property
    def surface(self) -> ScanSurface:
        """The scan's points and normals, shared by the coarse ICP and Gauss-Newton."""
        return ScanSurface(self.scan)

    def _landmarks(self, landmarks_px):
        if not landmarks_px:
            return np.zeros(0, int), np.zeros((0, 3))
        index, targets = [], []
        ox, oy = self.scan.offset
        for name, (u, v) in landmarks_px.items():
            if name not in self.model.landmarks:
                raise ReferencePointError(f"reference point {name!r}: this model has no such "
                                          f"landmark (it has {', '.join(sorted(self.model.landmarks))})")
            vertex = int(self.model.landmarks[name])
            position = int(np.searchsorted(self.crop, vertex))  # the crop's indices are sorted
            if position == len(self.crop) or self.crop[position] != vertex:
                continue  # outside the fitted crop: it cannot be matched
            cu, cv = int(round(u - ox)), int(round(v - oy))
            h, w = self.scan.shape
            window = self.scan.depth_mm[max(cv - 2, 0):cv + 3, max(cu - 2, 0):cu + 3]
            window = window[window > 0]
            if not (0 <= cu < w and 0 <= cv < h) or window.size == 0:
                raise ReferencePointError(f"reference point {name!r} at ({u:g}, {v:g}) has no "
                                          "depth in the face region")
            index.append(position)
            targets.append(backproject(self.scan.intrinsics, np.array([u - ox]), np.array([v - oy]),
                                       np.array([np.median(window)]))[0])
        return np.asarray(index, int), np.asarray(targets).reshape(-1, 3)

    def shape(self, alpha, expression=None) -> np.ndarray:
        """Crop vertices (m, 3), model frame, mm."""
        y = self.mean + self.shape_block[..., :len(alpha)] @ np.asarray(alpha, float)
        if expression is not None and len(expression) and self.expression_block is not None:
            y = y + self.expression_block @ np.asarray(expression, float)
        return y

    def posed(self, pose: Pose, alpha, expression=None) -> np.ndarray:
        return pose.apply(self.shape(alpha, expression))

    def posed_scene(self, pose: Pose, alpha, expression=None):
        """The posed crop (m, 3) and its Open3D ray-casting scene. The last pair is kept: a fit's
        metrics and its checks cast rays at the same instance, and building the scene is most
        of a cast (5 ms of a 5.5 ms cast on ICT's crop)."""
        x = self.posed(pose, alpha, expression)
        last = self._last_scene
        if last is None or not np.array_equal(last[0], x):
            x.setflags(write=False)  # the key of the kept scene: nobody may move it
            last = self._last_scene = (x, mesh_scene(x, self.triangles))
        return last

    def render(self, pose: Pose, alpha, expression=None) -> np.ndarray:
        """Model depth (NaN = no hit) at each valid scan pixel."""
        return self.renderer.render_scene(self.posed_scene(pose, alpha, expression)[1])

    def metrics(self, pose: Pose, alpha, expression=None) -> dict:
        """The thesis's errors of one candidate over the valid scan pixels."""
        model_depth = self.render(pose, alpha, expression)
        return self.metrics_from_depth(model_depth, self.posed(pose, alpha, expression))

    def metrics_from_depth(self, model_depth: np.ndarray, posed_crop: np.ndarray) -> dict:
        cap = self.options.miss_penalty_mm
        hit = np.isfinite(model_depth)
        diff = np.abs(self.scan_depth - np.where(hit, model_depth, 0.0))
        per_pixel = np.where(hit, np.minimum(diff, cap), cap)
        n = len(per_pixel)
        abs_error = float(per_pixel.sum())
        mean_abs = abs_error / n
        out = {
            "abs_error": abs_error,
            "relative_error_percent": 100.0 * mean_abs / self.range_mm,
            "mean_abs_mm": mean_abs,
            "rmse_mm": float(np.sqrt(np.mean(diff[hit] ** 2))) if hit.any() else float("nan"),
            "coverage": float(hit.mean()),
            "pixels": int(n),
            "range_mm": self.range_mm,
        }
        if len(self.landmark_index):
            d = np.linalg.norm(posed_crop[self.landmark_index] - self.landmark_targets, axis=1)
            out["landmark_error_mm"] = float(d.mean())
        return out

    def objective(self, pose: Pose, alpha, expression=None) -> float:
        """What the search methods minimise: mean capped |depth difference| in mm, plus the
        weighted reference-point distance (thesis eq. 7.2)."""
        m = self.metrics(pose, alpha, expression)
        return m["mean_abs_mm"] + self.options.landmark_weight * m.get("landmark_error_mm", 0.0)


@lru_cache(maxsize=4)
def _crop_layout(model: MorphableModel, components: int, n_expressions: int) -> tuple:
    """What a fit needs of the model's fixed crop (thesis 4.6), built once per model and size
    (models are compared by identity, as in identity_surface.surface_layout): the crop's vertex
    indices, its triangles renumbered, their normals operator, the crop's mean (m, 3) and its
    shape and expression blocks (m, 3, k) and (m, 3, e) or None, scaled to sigmas. Read-only."""
    crop = np.flatnonzero(model.regions["crop"])
    keep = np.isin(model.triangles, crop).all(axis=1)
    remap = -np.ones(model.n_vertices, dtype=np.int64)
    remap[crop] = np.arange(len(crop))
    triangles = remap[model.triangles[keep]].astype(np.int32)
    shape_block = model.component_block(components, crop) * model.sigma[:components]
    expression_block = None
    if n_expressions:
        eb = model.expression_basis.reshape(model.n_vertices, 3, -1)[crop]
        expression_block = eb * model.expression_sigma
    arrays = (crop, triangles, model.mean[crop], shape_block, expression_block)
    for a in arrays:
        if a is not None:
            a.setflags(write=False)
    return crop, triangles, VertexNormals(triangles, len(crop)), *arrays[2:]
