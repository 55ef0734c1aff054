"""Depth of a posed mesh in a camera, by Open3D's RaycastingScene."""
from __future__ import annotations

import numpy as np

from .camera import Intrinsics, pixel_rays
from .open3d_module import open3d


def pixel_grid(intrinsics: Intrinsics, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Column and row indices (u, v) of every pixel of an (H, W) image, row-major."""
    v, u = np.indices(shape)
    return u.ravel(), v.ravel()


def mesh_scene(vertices_mm: np.ndarray, triangles: np.ndarray):
    """An Open3D RaycastingScene of one mesh: build it once to cast several sets of rays."""
    o3d = open3d()

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices_mm, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)))
    return scene


def camera_rays(directions: np.ndarray):
    """Open3D rays from the camera centre along (n, 3) directions."""
    o3d = open3d()

    return o3d.core.Tensor(np.concatenate([np.zeros_like(directions), directions], axis=1)
                           .astype(np.float32))


class DepthRenderer:
    """Casts a fixed set of camera rays (one per pixel of interest) at posed meshes.

    The rays are built once; each `render` builds a scene for the given vertices and returns the
    depth along every ray (z in mm, because the rays have z = 1) with NaN where nothing is hit.
    """

    def __init__(self, intrinsics: Intrinsics, u: np.ndarray, v: np.ndarray):
        self._rays = camera_rays(pixel_rays(intrinsics, u, v))
        self.n_rays = len(u)

    def render(self, vertices_mm: np.ndarray, triangles: np.ndarray, *, normals: bool = False):
        """Depth (n_rays,) mm, NaN on a miss; with normals=True also the hit normals (n_rays, 3)."""
        return self.render_scene(mesh_scene(vertices_mm, triangles), normals=normals)

    def render_scene(self, scene, *, normals: bool = False):
        """`render` of a scene built already (see `mesh_scene`)."""
        hit = scene.cast_rays(self._rays)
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


def depth_along_rays(scene, directions: np.ndarray) -> np.ndarray:
    """z of the first hit (mm, inf on a miss) in a scene along camera rays with z = 1 directions."""
    return scene.cast_rays(camera_rays(directions))["t_hit"].numpy().astype(np.float64)
