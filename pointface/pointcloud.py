"""Point clouds in: `.pcd` / `.ply` files (read by Open3D) and Open3D PointCloud / RGBDImage
objects, turned into the depth map the fitter works on.

An organised cloud (a PCD whose HEIGHT > 1, one point per pixel, NaN where the sensor saw
nothing) is its own depth image: z per pixel; its intrinsics are estimated from the points
themselves (u = fx x / z + cx, least squares) unless given. An unorganised cloud is projected
through the given intrinsics into a z-buffer, the nearest point per pixel; without them through
the Kinect v1 preset, or, when its points are sparser than that camera's pixels, through a
camera whose focal length matches their spacing (`cloud_camera`). Coordinates in metres (a median depth below 20) are converted to mm.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .camera import DEFAULT_SOURCE, KINECT_V1, Intrinsics, project
from .errors import InputError
from .open3d_module import open3d

CLOUD_SUFFIXES = (".pcd", ".ply")
METRES_IF_BELOW = 20.0  # a median depth below this is in metres (no sensor sees faces at 20 mm)


def _header(f, last: bytes, limit: int = 200) -> tuple[list[list[str]], int]:
    """The words of each header line of an open .pcd / .ply file up to and including the line
    starting with `last` (DATA, end_header), and the byte offset of the body after it."""
    lines, offset = [], 0
    for line in iter(lambda: f.readline(1024), b""):
        offset += len(line)
        words = line.decode("ascii", "replace").split()
        lines.append(words)
        if line.startswith(last) or len(lines) >= limit:
            break
    return lines, offset


def _field(lines, name):
    return next((words[1:] for words in lines if words[:1] == [name]), None)


def pcd_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from a PCD header, or None when the file is not an organised PCD."""
    with open(path, "rb") as f:
        lines, _ = _header(f, b"DATA", limit=20)  # the header is a dozen text lines
    width, height = (int(_field(lines, k)[0]) if _field(lines, k) else None for k in ("WIDTH", "HEIGHT"))
    if width and height and height > 1:
        return width, height
    return None


PLY_TYPE_BYTES = {"char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2,
                  "uint16": 2, "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4,
                  "float32": 4, "double": 8, "float64": 8}


def cut_short(path: Path) -> str | None:
    """Why a .ply / .pcd file holds fewer points than its header says (cut short, damaged), or
    None: Open3D reads such a file with the missing points at (0, 0, 0) and only prints a
    warning, and a half face would then be fitted as if it were the scan."""
    ply = path.suffix.lower() == ".ply"
    with open(path, "rb") as f:
        if ply and f.read(3) != b"ply":
            return None  # not a PLY header Open3D could read either: its own error follows
        lines, offset = _header(f, b"end_header" if ply else b"DATA")
        body_bytes = os.path.getsize(path) - offset - (3 if ply else 0)

        def ascii_rows():  # the body's non-empty lines, read only for an ASCII file
            return sum(1 for line in f if line.strip())

        if ply:
            form = (_field(lines, "format") or [""])[0]
            elements = []  # [name, count, bytes per row, or None when a row has a list]
            for words in lines:
                if words[:1] == ["element"] and len(words) == 3:
                    elements.append([words[1], int(words[2]), 0])
                elif words[:1] == ["property"] and len(words) > 1 and elements and elements[-1][2] is not None:
                    elements[-1][2] = None if words[1] == "list" else elements[-1][2] + PLY_TYPE_BYTES.get(words[1], 0)
            vertices = next((count for name, count, _ in elements if name == "vertex"), 0)
            if form == "ascii":
                rows = ascii_rows()
                if rows < vertices:
                    return f"cut short or damaged: {rows} rows after the header, {vertices} vertices declared"
                return None
            needed = 0
            for name, count, row in elements:  # the vertices' bytes, and whatever fixed rows precede them
                if row is None:
                    break
                needed += count * row
                if name == "vertex":
                    if body_bytes < needed:
                        return (f"cut short or damaged: {body_bytes} bytes after the header, "
                                f"{needed} needed for its {vertices} vertices")
                    break
            return None
        try:
            points = int(_field(lines, "POINTS")[0])
            form = _field(lines, "DATA")[0]
            sizes = _field(lines, "SIZE")
            row = sum(int(s) * int(c) for s, c in zip(sizes, _field(lines, "COUNT") or ["1"] * len(sizes)))
        except (TypeError, IndexError, ValueError):
            return None
        if form == "ascii":
            rows = ascii_rows()
            if rows < points:
                return f"cut short or damaged: {rows} rows after the header, {points} points declared"
        elif form == "binary" and body_bytes < points * row:
            return f"cut short or damaged: {body_bytes} bytes after the header, {points * row} needed for its {points} points"
    return None


def _quietly(call):
    """Run `call` with Open3D's and its C readers' messages kept off stderr (pointface says
    what went wrong, in one line)."""
    import sys

    o3d = open3d()
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null, o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            os.dup2(null.fileno(), 2)
            return call()
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def read_cloud(path) -> tuple[np.ndarray, tuple[int, int] | None]:
    """Points (n, 3) as stored (NaN kept) and the organised (width, height), or None."""
    o3d = open3d()

    path = Path(path)
    try:
        size = pcd_size(path) if path.suffix.lower() == ".pcd" else None
        short = cut_short(path)
    except (OSError, ValueError, IndexError):
        raise InputError(f"{path}: not a readable {path.suffix} header") from None
    if short:
        raise InputError(f"{path}: {short}")
    cloud = _quietly(lambda: o3d.io.read_point_cloud(str(path), remove_nan_points=False,
                                                     remove_infinite_points=False))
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
    """(depth (H, W) float mm, 0 = none; intrinsics) of a point cloud in the camera frame.
    intrinsics None: the cloud's own camera (`cloud_camera`)."""
    points = _to_mm(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    if size is not None:
        width, height = size
        z = points[:, 2].reshape(height, width)
        depth = np.where(np.isfinite(z) & (z > 0), z, 0.0)
        return depth, intrinsics or estimate_intrinsics(points, size)
    k = intrinsics or cloud_camera(points, None)[0]
    depth = _z_buffer(points, k)
    empty = _empty_share(depth > 0)
    if empty > MAX_EMPTY_SHARE:
        # projected through a camera finer than the one that took it (a Kinect v2 cloud through
        # the Kinect v1 preset): a sieve of points, on which no face would be found
        raise InputError(f"the cloud's points are sparser than the camera's pixels: "
                         f"{100 * empty:.0f} % of the pixels inside it are empty at fx {k.fx:g} "
                         "px; give a camera no finer than its points (--intrinsics or a sidecar: "
                         "the one it was taken with, e.g. kinect-v2, or a smaller focal length "
                         "for a thinned cloud)"
                         + (", or none to have it estimated from the points" if intrinsics else ""))
    return depth, Intrinsics(k.fx, k.fy, k.cx, k.cy, depth.shape[1], depth.shape[0])


def _z_buffer(points_mm: np.ndarray, k: Intrinsics) -> np.ndarray:
    """The nearest point's z per pixel of camera `k` (its size, else 640x480), 0 = none."""
    width, height = k.width or 640, k.height or 480
    good = np.isfinite(points_mm).all(axis=1) & (points_mm[:, 2] > 0)
    uv = np.rint(project(k, points_mm[good])).astype(np.int64)
    z = points_mm[good, 2]
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    if not inside.any():
        raise InputError("no point of the cloud projects into the image with these intrinsics")
    if inside.mean() < 0.5:  # a cut edge would pass for holes: say what is wrong
        raise InputError(f"{100 * (1 - inside.mean()):.0f} % of the cloud's points fall outside the "
                         f"{width}x{height} image at fx {k.fx:g}, cx {k.cx:g}, cy {k.cy:g} px; give "
                         "the camera it was taken with (--intrinsics or a sidecar)")
    depth = np.full((height, width), np.inf)
    np.minimum.at(depth, (uv[inside, 1], uv[inside, 0]), z[inside])  # the nearest point wins
    depth[np.isinf(depth)] = 0.0
    return depth


# Sensor clouds projected through their own camera leave holes of their own: 17 % inside the
# outline for the PCL Kinect v1 frame, 12 % for a kinect2-faces crop and 24 % for a 512x424
# frame made of one; the same Kinect v2 clouds through the Kinect v1 preset 63 % and 50 %.
MAX_EMPTY_SHARE = 0.4
SPACING_SAMPLE = 20_000  # points whose neighbour distance estimates a sparse cloud's focal length


def _empty_share(valid: np.ndarray) -> float:
    """Share of empty pixels inside the outline of `valid` (its 2-pixel closing, eroded)."""
    from scipy.ndimage import binary_closing, binary_erosion

    inside = binary_erosion(binary_closing(valid, np.ones((3, 3), bool), iterations=2),
                            np.ones((3, 3), bool))
    return float(np.mean(~valid[inside])) if inside.any() else 0.0


def spacing_focal(points_mm: np.ndarray) -> float:
    """The focal length (px) at which a cloud's points lie about one pixel apart: the median of
    depth over the distance to the nearest other point. A sensor's own cloud gives 8-9 % less
    than its camera (the neighbours of a sloped surface are farther than a pixel apart): 339 px
    for a Kinect v2 crop (365), 525 for the PCL Kinect v1 frame (576), so it leaves no sieve."""
    from scipy.spatial import cKDTree

    good = points_mm[np.isfinite(points_mm).all(axis=1) & (points_mm[:, 2] > 0)]
    # a cloud merged from two captures or written twice holds every point again: one each
    good = good[np.sort(np.unique(np.round(good, 1), axis=0, return_index=True)[1])]
    if len(good) < 100:
        raise InputError("too few points in the cloud to estimate a camera for it")
    sample = good[::max(1, len(good) // SPACING_SAMPLE)]
    distance = cKDTree(good).query(sample, k=2)[0][:, 1]
    apart = distance > 0  # duplicated points say nothing about the spacing
    if apart.sum() < 100:
        raise InputError("the cloud's points coincide: no camera can be estimated for it")
    return float(np.median(sample[apart, 2] / distance[apart]))


def cloud_camera(points_mm: np.ndarray, size: tuple[int, int] | None) -> tuple[Intrinsics, str]:
    """The camera a cloud without given intrinsics is seen through, and where it came from: an
    organised cloud's own (estimated from its points); for an unorganised one the Kinect v1
    preset, unless its points are sparser than that camera's pixels (a Kinect v2 cloud, a
    voxel-thinned one): then a camera of the preset's size whose focal length matches their
    spacing (`spacing_focal`)."""
    if size is not None:
        return estimate_intrinsics(points_mm, size), "estimated from the organised point cloud"
    if _empty_share(_z_buffer(points_mm, KINECT_V1) > 0) <= MAX_EMPTY_SHARE:
        return KINECT_V1, DEFAULT_SOURCE
    from dataclasses import replace

    focal = min(spacing_focal(points_mm), KINECT_V1.fx)
    for _ in range(5):  # an uneven cloud (randomly thinned) can still be a sieve: coarser then
        if _empty_share(_z_buffer(points_mm, replace(KINECT_V1, fx=focal, fy=focal)) > 0) <= MAX_EMPTY_SHARE:
            break
        focal *= 0.8
    return (replace(KINECT_V1, fx=focal, fy=focal),
            "estimated from the point cloud's spacing: the Kinect v1 preset is finer than its points")


def cloud_intrinsics(path) -> tuple[Intrinsics, str]:
    """`cloud_camera` of a cloud file."""
    points, size = read_cloud(path)
    try:
        return cloud_camera(_to_mm(points), size)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None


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
    elif isinstance(geometry, o3d.geometry.PointCloud):  # no intrinsics: its own (cloud_camera)
        depth, k = depth_from_points(np.asarray(geometry.points), intrinsics=intrinsics)
    else:
        raise InputError(f"expected an Open3D PointCloud or RGBDImage, not {type(geometry).__name__}")
    depth = check_depth_map(depth, source="open3d geometry", intrinsics=k)
    from dataclasses import replace

    if k.width is None or k.height is None:
        k = replace(k, width=depth.shape[1], height=depth.shape[0])
    return DepthMap(depth, k, "open3d geometry")
