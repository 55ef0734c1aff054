"""Point clouds in: `.pcd` / `.ply` files (read by Open3D) and Open3D PointCloud / RGBDImage
objects, turned into the depth map the fitter works on.

An organised cloud (a PCD whose HEIGHT > 1, one point per pixel, NaN where the sensor saw
nothing) is its own depth image: z per pixel; its intrinsics are estimated from the points
themselves (u = fx x / z + cx, least squares) unless given. An unorganised cloud is projected
through the given intrinsics (default: the Kinect v1 preset) into a z-buffer, the nearest point
per pixel. Coordinates in metres (a median depth below 20) are converted to mm.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .camera import KINECT_V1, Intrinsics, project
from .errors import InputError
from .open3d_module import open3d

CLOUD_SUFFIXES = (".pcd", ".ply")
METRES_IF_BELOW = 20.0  # a median depth below this is in metres (no sensor sees faces at 20 mm)


def pcd_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from a PCD header, or None when the file is not an organised PCD."""
    width = height = None
    with open(path, "rb") as f:
        for _ in range(20):  # the header is a dozen text lines
            line = f.readline(256).decode("ascii", "replace").strip()
            if line.startswith("WIDTH"):
                width = int(line.split()[1])
            elif line.startswith("HEIGHT"):
                height = int(line.split()[1])
            elif line.startswith("DATA"):
                break
    if width and height and height > 1:
        return width, height
    return None


def read_cloud(path) -> tuple[np.ndarray, tuple[int, int] | None]:
    """Points (n, 3) as stored (NaN kept) and the organised (width, height), or None."""
    o3d = open3d()

    path = Path(path)
    try:
        size = pcd_size(path) if path.suffix.lower() == ".pcd" else None
    except (OSError, ValueError, IndexError):
        raise InputError(f"{path}: not a readable PCD header") from None
    cloud = o3d.io.read_point_cloud(str(path), remove_nan_points=False, remove_infinite_points=False)
    points = np.asarray(cloud.points, dtype=np.float64)
    if len(points) == 0:
        raise InputError(f"{path}: no points in this point cloud (or not a readable {path.suffix} file)")
    if size is not None and size[0] * size[1] != len(points):
        size = None  # the header's organisation does not match what was read: treat as a cloud
    return points, size


def _to_mm(points: np.ndarray) -> np.ndarray:
    z = points[:, 2]
    z = z[np.isfinite(z) & (z > 0)]
    if len(z) == 0:
        raise InputError("the point cloud has no point in front of the camera (z > 0)")
    return points * 1000.0 if np.median(z) < METRES_IF_BELOW else points


def estimate_intrinsics(points_mm: np.ndarray, size: tuple[int, int]) -> Intrinsics:
    """fx, fy, cx, cy of an organised cloud by least squares over its valid points."""
    width, height = size
    v, u = np.divmod(np.arange(width * height), width)
    good = np.isfinite(points_mm).all(axis=1) & (points_mm[:, 2] > 0)
    if good.sum() < 100:
        raise InputError("too few valid points in the organised cloud to estimate its camera")
    x, y, z = points_mm[good].T
    fx, cx = np.linalg.lstsq(np.stack([x / z, np.ones_like(z)], axis=1), u[good], rcond=None)[0]
    fy, cy = np.linalg.lstsq(np.stack([y / z, np.ones_like(z)], axis=1), v[good], rcond=None)[0]
    from .camera import _checked

    return _checked(Intrinsics(float(fx), float(fy), float(cx), float(cy), width, height),
                    "the organised cloud's estimated camera (a mirrored cloud?)")


def depth_from_points(points, *, size: tuple[int, int] | None = None,
                      intrinsics: Intrinsics | None = None) -> tuple[np.ndarray, Intrinsics]:
    """(depth (H, W) float mm, 0 = none; intrinsics) of a point cloud in the camera frame."""
    points = _to_mm(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    if size is not None:
        width, height = size
        z = points[:, 2].reshape(height, width)
        depth = np.where(np.isfinite(z) & (z > 0), z, 0.0)
        return depth, intrinsics or estimate_intrinsics(points, size)
    k = intrinsics or KINECT_V1
    width, height = k.width or 640, k.height or 480
    good = np.isfinite(points).all(axis=1) & (points[:, 2] > 0)
    uv = np.rint(project(k, points[good])).astype(np.int64)
    z = points[good, 2]
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    if not inside.any():
        raise InputError("no point of the cloud projects into the image with these intrinsics")
    depth = np.full((height, width), np.inf)
    np.minimum.at(depth, (uv[inside, 1], uv[inside, 0]), z[inside])  # the nearest point wins
    depth[np.isinf(depth)] = 0.0
    empty = _empty_share(depth > 0)
    if empty > MAX_EMPTY_SHARE:
        # projected through a camera finer than the one that took it (a Kinect v2 cloud through
        # the Kinect v1 preset): a sieve of points, on which no face would be found
        raise InputError(f"the cloud's points are sparser than the camera's pixels: "
                         f"{100 * empty:.0f} % of the pixels inside it are empty at fx {k.fx:g} "
                         "px; give a camera no finer than its points (--intrinsics or a sidecar: "
                         "the one it was taken with, e.g. kinect-v2, or a smaller focal length "
                         "for a thinned cloud)")
    return depth, Intrinsics(k.fx, k.fy, k.cx, k.cy, width, height)


# Sensor clouds projected through their own camera leave holes of their own: 17 % inside the
# outline for the PCL Kinect v1 frame, 12 % for a kinect2-faces crop and 24 % for a 512x424
# frame made of one; the same Kinect v2 clouds through the Kinect v1 preset 63 % and 50 %.
MAX_EMPTY_SHARE = 0.4


def _empty_share(valid: np.ndarray) -> float:
    """Share of empty pixels inside the outline of `valid` (its 2-pixel closing, eroded)."""
    from scipy.ndimage import binary_closing, binary_erosion

    inside = binary_erosion(binary_closing(valid, np.ones((3, 3), bool), iterations=2),
                            np.ones((3, 3), bool))
    return float(np.mean(~valid[inside])) if inside.any() else 0.0


def cloud_intrinsics(path) -> Intrinsics | None:
    """The camera of an organised cloud file (estimated from its points), None for others."""
    points, size = read_cloud(path)
    if size is None:
        return None
    return estimate_intrinsics(_to_mm(points), size)


def from_open3d(geometry, intrinsics: Intrinsics | None = None):
    """A DepthMap from an Open3D PointCloud (camera frame, m or mm) or RGBDImage (its depth,
    m as Open3D stores it after create_from_color_and_depth, or raw mm)."""
    o3d = open3d()

    from .depth import DepthMap, check_depth_map

    if isinstance(geometry, o3d.geometry.RGBDImage):
        raw = np.asarray(geometry.depth, dtype=np.float64)
        valid = raw[raw > 0]
        depth = raw * 1000.0 if valid.size and np.median(valid) < METRES_IF_BELOW else raw
        k = intrinsics or KINECT_V1
    elif isinstance(geometry, o3d.geometry.PointCloud):
        depth, k = depth_from_points(np.asarray(geometry.points), intrinsics=intrinsics)
    else:
        raise InputError(f"expected an Open3D PointCloud or RGBDImage, not {type(geometry).__name__}")
    depth = check_depth_map(depth, source="open3d geometry", intrinsics=k)
    from dataclasses import replace

    if k.width is None or k.height is None:
        k = replace(k, width=depth.shape[1], height=depth.shape[0])
    return DepthMap(depth, k, "open3d geometry")
