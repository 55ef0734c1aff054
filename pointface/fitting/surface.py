"""The scan as a surface: per-pixel points and normals, and sub-pixel lookup along camera rays."""
from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter

from ..camera import backproject
from ..depth import DepthMap


class ScanSurface:
    """Back-projected scan points and normals (from a lightly smoothed depth) per pixel."""

    def __init__(self, scan: DepthMap):
        depth = scan.depth_mm
        valid = depth > 0
        h, w = depth.shape
        v, u = np.indices((h, w))
        k = scan.intrinsics
        # Normalised convolution ignores holes; the normals then see ~2 px of smoothing only.
        weight = gaussian_filter(valid.astype(float), 1.5)
        smooth = gaussian_filter(np.where(valid, depth, 0.0), 1.5) / np.maximum(weight, 1e-6)
        p = backproject(k, u, v, smooth)
        du = np.zeros_like(p)
        dv = np.zeros_like(p)
        du[:, 1:-1] = p[:, 2:] - p[:, :-2]
        dv[1:-1] = p[2:] - p[:-2]
        n = np.cross(du, dv)
        n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
        n *= -np.sign(np.sum(n * p, axis=-1, keepdims=True))  # toward the camera
        near = np.ones_like(valid)
        near[:, 1:-1] &= valid[:, 2:] & valid[:, :-2]
        near[1:-1] &= valid[2:] & valid[:-2]
        near[[0, -1], :] = False
        near[:, [0, -1]] = False
        self.normals = n
        self.depth = depth
        # A pixel is usable where its neighbours are valid and no depth edge runs through it.
        jump = np.zeros_like(valid)
        jump[:, 1:-1] |= np.abs(depth[:, 2:] - depth[:, :-2]) > 15.0
        jump[1:-1] |= np.abs(depth[2:] - depth[:-2]) > 15.0
        self.valid = valid & near & ~jump
        self.intrinsics = k
        self.shape = (h, w)

    def point_cloud(self) -> tuple[np.ndarray, np.ndarray]:
        """Points (n, 3) and their unit normals (n, 3) at every usable pixel, row-major."""
        v, u = np.nonzero(self.valid)
        return backproject(self.intrinsics, u, v, self.depth[v, u]), self.normals[v, u]

    def lookup(self, x: np.ndarray, usable: np.ndarray | None = None):
        """Correspondences of camera points x (m, 3) on their own camera rays: the scan's depth
        and normal interpolated bilinearly at the sub-pixel projection. Returns (ok, points,
        normals); a point whose four neighbouring pixels are not all usable (default: valid)
        has no partner."""
        usable = self.valid if usable is None else usable
        k = self.intrinsics
        z = np.maximum(x[:, 2], 1e-6)
        u = k.fx * x[:, 0] / z + k.cx
        v = k.fy * x[:, 1] / z + k.cy
        h, w = self.shape
        inside = (x[:, 2] > 0) & (u >= 0) & (u < w - 1) & (v >= 0) & (v < h - 1)
        u0 = np.where(inside, np.floor(u), 0).astype(int)
        v0 = np.where(inside, np.floor(v), 0).astype(int)
        fu, fv = (u - u0)[:, None], (v - v0)[:, None]
        ok = inside.copy()
        depth = np.zeros(len(x))
        normal = np.zeros((len(x), 3))
        # Flat pixel indices: one gather per corner and array (Gauss-Newton looks up every
        # iteration; 2-D fancy indexing took twice as long).
        corner = v0 * w + u0
        usable_px, depth_px = usable.ravel(), self.depth.ravel()
        normal_px = self.normals.reshape(-1, 3)
        for step, wt in ((0, (1 - fu) * (1 - fv)), (1, fu * (1 - fv)),
                         (w, (1 - fu) * fv), (w + 1, fu * fv)):
            at = corner + step
            ok &= usable_px[at]
            depth += wt[:, 0] * depth_px[at]
            normal += wt * normal_px[at]
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        points = x / z[:, None] * depth[:, None]
        return ok, points, normal
