"""Depth maps: loading every input format, checks, the depth band and ROI crops.

Depth is kept in millimetres as float64 with 0 meaning "no data" (the Kinect's own convention).
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .camera import Intrinsics, backproject
from .errors import InputError
from .open3d_module import open3d

MIN_VALID_PIXELS = 100
# Float depth whose valid values all lie below this is taken to be in metres (a face at 20 mm is
# not a Kinect scan; a face at 20 m is not either).
METRES_IF_BELOW = 20.0


@dataclass(frozen=True)
class DepthMap:
    """A depth image in mm (H, W) float64, 0 = missing, with the intrinsics of exactly these pixels.

    `offset` is the (column, row) of pixel (0, 0) in the original scan, for plots and reports.
    """

    depth_mm: np.ndarray
    intrinsics: Intrinsics
    source: str = "<array>"
    offset: tuple[int, int] = (0, 0)

    @property
    def shape(self) -> tuple[int, int]:
        return self.depth_mm.shape

    @property
    def valid(self) -> np.ndarray:
        return self.depth_mm > 0

    def points(self) -> np.ndarray:
        """Camera-frame points (n, 3) mm of the valid pixels, row-major order."""
        v, u = np.nonzero(self.valid)
        return backproject(self.intrinsics, u, v, self.depth_mm[v, u])

    def to_open3d(self):
        """The valid pixels as an Open3D PointCloud (camera frame, mm)."""
        o3d = open3d()

        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points()))

    def crop(self, x: int, y: int, w: int, h: int) -> "DepthMap":
        """The sub-image of columns x..x+w and rows y..y+h; the principal point moves with it."""
        return DepthMap(self.depth_mm[y:y + h, x:x + w].copy(), self.intrinsics.shifted(x, y, w, h),
                        self.source, (self.offset[0] + x, self.offset[1] + y))

    def with_depth(self, depth_mm: np.ndarray) -> "DepthMap":
        return replace(self, depth_mm=depth_mm)


def check_depth_map(array, *, source: str = "<array>", intrinsics: Intrinsics | None = None
                    ) -> np.ndarray:
    """Validate a raw depth array and return it as float64 mm (0 = missing).

    Accepts (H, W) unsigned 16-bit mm or float in metres or mm (detected from the values).
    Refuses colour/8-bit images, NaN, negative depth, a size that contradicts the intrinsics and
    maps with fewer than MIN_VALID_PIXELS valid pixels.
    """
    a = np.asarray(array)
    if a.ndim == 3 and a.shape[2] in (1,):
        a = a[:, :, 0]
    if a.ndim != 2:
        raise InputError(f"{source}: shape {a.shape}, expected a single-channel depth map (H, W)")
    if a.dtype == np.uint8 or a.dtype == bool:
        raise InputError(f"{source}: 8-bit image, expected 16-bit depth in mm (or float metres)")
    if not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
        raise InputError(f"{source}: dtype {a.dtype} is not a numeric depth map")
    depth = a.astype(np.float64)
    if np.isnan(depth).any():
        raise InputError(f"{source}: contains NaN depth; store missing pixels as 0")
    if np.isinf(depth).any():
        raise InputError(f"{source}: contains infinite depth; store missing pixels as 0")
    if (depth < 0).any():
        raise InputError(f"{source}: contains negative depth (min {depth.min():g})")
    if intrinsics is not None and intrinsics.width and intrinsics.height:
        if depth.shape != (intrinsics.height, intrinsics.width):
            raise InputError(f"{source}: shape {depth.shape} does not match the intrinsics' "
                             f"{intrinsics.width}x{intrinsics.height} pixels (give its camera: "
                             "--intrinsics, a sidecar, or intrinsics= in Python)")
    valid = depth > 0
    if valid.sum() < MIN_VALID_PIXELS:
        raise InputError(f"{source}: only {int(valid.sum())} pixels have depth "
                         f"(at least {MIN_VALID_PIXELS} needed)")
    if np.issubdtype(a.dtype, np.floating) and depth[valid].max() < METRES_IF_BELOW:
        depth *= 1000.0
    return depth


def load_depth(path, intrinsics: Intrinsics | None = None, *, depth_scale: float | None = None) -> DepthMap:
    """Read a depth map: a 16-bit PNG (mm, 0 = none), a .npy array, a .mat file holding one 2-D
    matrix, or a point cloud (.pcd, .ply; see pointcloud.py).

    intrinsics : the camera; None (default) takes the `scan.intrinsics.json` sidecar beside the
        file when there is one (as the CLI does), else an organised cloud's own (estimated from
        its points), else the Kinect v1 preset
    depth_scale : the file's depth units per metre (1000 for mm, 5000 for TUM's PNGs); None:
        mm for integer images, metres or mm detected for float arrays and clouds
    """
    from .safeio import MAX_SCAN_BYTES, regular_file

    path = regular_file(path, "depth map file", MAX_SCAN_BYTES)
    if depth_scale is not None and not (np.isfinite(depth_scale) and depth_scale > 0):
        raise InputError(f"depth scale {depth_scale!r}: must be a positive number of units per metre")
    if intrinsics is None:
        from .camera import resolve_intrinsics

        intrinsics, _ = resolve_intrinsics(None, path)
    suffix = path.suffix.lower()
    if suffix in (".pcd", ".ply"):
        from .pointcloud import depth_from_points, read_cloud

        points, size = read_cloud(path)
        if depth_scale is not None:
            points = points * (1000.0 / depth_scale)
        try:
            raw, intrinsics = depth_from_points(points, size=size, intrinsics=intrinsics)
        except InputError as exc:
            raise InputError(f"{path}: {exc}") from None
    elif suffix == ".npy":
        raw = _read_npy(path)
    elif suffix == ".mat":
        raw = _read_mat(path)
    else:
        raw = _read_image(path)
    if depth_scale is not None and suffix not in (".pcd", ".ply"):
        raw = np.asarray(raw, dtype=np.float64) * (1000.0 / depth_scale)
    depth = check_depth_map(raw, source=str(path), intrinsics=intrinsics)
    if intrinsics.width is None or intrinsics.height is None:
        intrinsics = replace(intrinsics, width=depth.shape[1], height=depth.shape[0])
    return DepthMap(depth, intrinsics, str(path))


def _read_image(path: Path) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    from .safeio import MAX_PIXELS

    try:
        with Image.open(path) as img:
            if img.width * img.height > MAX_PIXELS:  # checked before decoding: no bombs
                raise InputError(f"{path}: {img.width}x{img.height} pixels, more than a depth map "
                                 f"can be ({MAX_PIXELS} at most)")
            mode = img.mode
            if mode in ("L", "P", "1", "LA"):
                raise InputError(f"{path}: 8-bit image (mode {mode}), expected 16-bit depth in mm")
            if mode in ("RGB", "RGBA", "CMYK", "YCbCr"):
                raise InputError(f"{path}: colour image (mode {mode}), "
                                 "expected a single-channel 16-bit depth map in mm")
            return np.array(img)
    except Image.DecompressionBombError:
        raise InputError(f"{path}: its header claims more pixels than a depth map can have "
                         f"({MAX_PIXELS} at most)") from None
    except UnidentifiedImageError:
        raise InputError(f"{path}: not a readable image (neither PNG nor another format "
                         f"Pillow knows)") from None
    except (OSError, SyntaxError, ValueError) as exc:
        if isinstance(exc, OSError) and exc.errno is not None:  # the system refused: permissions
            raise InputError(f"{path}: cannot read it ({exc.strerror})") from None
        # PIL's own OSError for a truncated or damaged file; ValueError: e.g. a text chunk
        # beyond PIL's limit
        raise InputError(f"{path}: not a readable image (damaged or cut short: "
                         f"{exc or exc.__class__.__name__})") from None


def _read_npy(path: Path) -> np.ndarray:
    from .safeio import MAX_PIXELS

    try:
        with open(path, "rb") as f:  # the header first: it may claim any size
            version = np.lib.format.read_magic(f)
            header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                      else np.lib.format.read_array_header_2_0)
            shape, _, dtype = header(f)
        if dtype.hasobject:
            raise InputError(f"{path}: a .npy of Python objects (a pickle), not a depth map")
        if int(np.prod(shape, dtype=np.float64)) > MAX_PIXELS:
            raise InputError(f"{path}: an array of shape {shape}, more than a depth map can be")
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise InputError(f"{path}: not a readable .npy array ({exc})") from None


def _read_mat(path: Path) -> np.ndarray:
    import scipy.io

    try:
        data = scipy.io.loadmat(path)
    except Exception as exc:  # scipy raises several unrelated types for a bad file
        raise InputError(f"{path}: not a readable MATLAB file ({exc.__class__.__name__})") from None
    matrices = {k: v for k, v in data.items() if not k.startswith("__")
                and isinstance(v, np.ndarray) and v.ndim == 2 and min(v.shape) > 1
                and v.dtype.kind in "uif"}
    if len(matrices) != 1:
        raise InputError(f"{path}: expected one 2-D depth matrix, found {len(matrices)} "
                         f"({', '.join(sorted(matrices)) or 'none'})")
    return next(iter(matrices.values()))


def depth_band(depth: DepthMap, near_mm: float, far_mm: float) -> DepthMap:
    """Keep depths in [near_mm, far_mm] (the thesis kept 700-800 mm); the rest becomes 0."""
    if not near_mm < far_mm:
        raise InputError(f"depth band: near ({near_mm:g} mm) must be below far ({far_mm:g} mm)")
    d = depth.depth_mm
    kept = np.where((d >= near_mm) & (d <= far_mm), d, 0.0)
    inside = int((kept > 0).sum())
    if inside < MIN_VALID_PIXELS:
        valid = d[d > 0]
        low, middle, high = np.percentile(valid, [5, 50, 95])
        what = "nothing" if not inside else f"only {inside} pixels (a face needs {MIN_VALID_PIXELS})"
        raise InputError(f"{depth.source}: {what} inside the depth band {near_mm:g}-{far_mm:g} mm "
                         f"(most of the scan lies at {low:.0f}-{high:.0f} mm, median {middle:.0f}; "
                         "change --near/--far or leave them out)")
    return depth.with_depth(kept)


def median_filtered(depth: DepthMap, size: int = 3) -> DepthMap:
    """Median filter over valid pixels only; holes stay holes."""
    from scipy.ndimage import median_filter

    d = depth.depth_mm
    filled = np.where(d > 0, d, np.nan)
    smoothed = median_filter(np.nan_to_num(filled, nan=0.0), size=size)
    return depth.with_depth(np.where(d > 0, smoothed, 0.0))


def crop_roi(depth: DepthMap, roi: tuple[int, int, int, int]) -> DepthMap:
    """MATLAB imcrop-like (x, y, w, h) crop in pixels; refuses a rectangle outside the image."""
    x, y, w, h = (int(r) for r in roi)
    height, width = depth.shape
    if w <= 0 or h <= 0 or x < 0 or y < 0 or x + w > width or y + h > height:
        raise InputError(f"{depth.source}: ROI x={x},y={y},w={w},h={h} lies outside the "
                         f"{width}x{height} image")
    out = depth.crop(x, y, w, h)
    if out.valid.sum() < MIN_VALID_PIXELS:
        raise InputError(f"{depth.source}: ROI x={x},y={y},w={w},h={h} holds almost no depth")
    return out


@dataclass(frozen=True)
class Preprocessing:
    """How a frame is prepared before the face is looked for (localise.py): an optional fixed
    depth band (the thesis kept 700-800 mm; None = none, the localiser finds the head at any
    range), an optional ROI, and an optional median filter (size in pixels, 0 = off)."""

    near_mm: float | None = None
    far_mm: float | None = None
    roi: tuple[int, int, int, int] | None = None
    median_px: int = 0
    depth_scale: float | None = None  # the file's units per metre (load_depth); None: mm / detected


THESIS_BAND_MM = (700.0, 800.0)


def preprocess(depth: DepthMap, options: Preprocessing = Preprocessing()) -> DepthMap:
    """Band crop (when near or far is set; the other end open), then the ROI, then the filter."""
    out = depth
    if options.near_mm is not None or options.far_mm is not None:
        near = 0.0 if options.near_mm is None else options.near_mm
        far = np.inf if options.far_mm is None else options.far_mm
        out = depth_band(out, near, far)
    if options.roi is not None:
        out = crop_roi(out, options.roi)
    if options.median_px and options.median_px > 1:
        out = median_filtered(out, options.median_px)
    return out


def band_range_mm(options: Preprocessing) -> float | None:
    """The depth range that normalises the relative error (thesis eq. 5.1 used 255 grey levels):
    a fixed band's far - near, else None (the fit uses its face region's depth span)."""
    if options.near_mm is not None and options.far_mm is not None:
        return float(options.far_mm - options.near_mm)
    return None
