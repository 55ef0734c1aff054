"""Depth of a posed mesh in a camera, by Open3D's RaycastingScene."""
from __future__ import annotations

import numpy as np

from .camera import Intrinsics, pixel_rays


def pixel_grid(intrinsics: Intrinsics, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Column and row indices (u, v) of every pixel of an (H, W) image, row-major."""
    v, u = np.indices(shape)
    return u.ravel(), v.ravel()


class DepthRenderer:
    """Casts a fixed set of camera rays (one per pixel of interest) at posed meshes.

    The rays are built once; each `render` builds a scene for the given vertices and returns the
    depth along every ray (z in mm, because the rays have z = 1) with NaN where nothing is hit.
    """

    def __init__(self, intrinsics: Intrinsics, u: np.ndarray, v: np.ndarray):
        import open3d as o3d

        self._o3d = o3d
        d = pixel_rays(intrinsics, u, v)
        rays = np.concatenate([np.zeros_like(d), d], axis=1).astype(np.float32)
        self._rays = o3d.core.Tensor(rays)
        self.n_rays = len(rays)

    def scene(self, vertices_mm: np.ndarray, triangles: np.ndarray):
        o3d = self._o3d
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices_mm, dtype=np.float32)),
                            o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)))
        return scene

    def render(self, vertices_mm: np.ndarray, triangles: np.ndarray, *, normals: bool = False):
        """Depth (n_rays,) mm, NaN on a miss; with normals=True also the hit normals (n_rays, 3)."""
        hit = self.scene(vertices_mm, triangles).cast_rays(self._rays)
        depth = hit["t_hit"].numpy().astype(np.float64)
        depth[~np.isfinite(depth)] = np.nan
        if normals:
            return depth, hit["primitive_normals"].numpy().astype(np.float64)
        return depth


def render_depth_image(vertices_mm: np.ndarray, triangles: np.ndarray, intrinsics: Intrinsics,
                       shape: tuple[int, int]) -> np.ndarray:
    """A full (H, W) depth image in mm of a camera-frame mesh, 0 where nothing is hit."""
    u, v = pixel_grid(intrinsics, shape)
    depth = DepthRenderer(intrinsics, u, v).render(vertices_mm, triangles)
    return np.nan_to_num(depth, nan=0.0).reshape(shape)


def depth_along_rays(vertices_mm: np.ndarray, triangles: np.ndarray, directions: np.ndarray
                     ) -> np.ndarray:
    """z of the first hit (mm, inf on a miss) along camera rays with z = 1 directions (n, 3)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices_mm, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)))
    rays = np.concatenate([np.zeros_like(directions), directions], axis=1).astype(np.float32)
    return scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
