"""Pinhole camera intrinsics (OpenCV frame: x right, y down, z forward), presets, (back-)projection."""
from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .errors import InputError


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels; width/height are optional (None: any image size)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int | None = None
    height: int | None = None

    def shifted(self, x0: int, y0: int, width: int, height: int) -> "Intrinsics":
        """The intrinsics of the sub-image starting at column x0, row y0 (an ROI crop)."""
        return replace(self, cx=self.cx - x0, cy=self.cy - y0, width=width, height=height)

    def to_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "width": self.width, "height": self.height}


# Kinect for Xbox 360 raw depth camera (Biwi head-pose convention, centred principal point).
KINECT_V1 = Intrinsics(fx=575.816, fy=575.816, cx=319.5, cy=239.5, width=640, height=480)
# Kinect for Xbox One, Open3D's Kinect2DepthCameraDefault.
KINECT_V2 = Intrinsics(fx=365.456, fy=365.456, cx=254.878, cy=205.395, width=512, height=424)
PRESETS = {"kinect-v1": KINECT_V1, "kinect-v2": KINECT_V2}
DEFAULT_SOURCE = "preset kinect-v1 (default)"  # where the intrinsics of a scan with no camera came from


def parse_intrinsics(text: str) -> Intrinsics:
    """A preset name, 'FX,FY,CX,CY', or a JSON file with fx, fy, cx, cy (optional width, height)."""
    if text in PRESETS:
        return PRESETS[text]
    parts = text.split(",")
    if len(parts) == 4:
        try:
            fx, fy, cx, cy = (float(p) for p in parts)
        except ValueError:
            raise InputError(f"intrinsics {text!r}: expected four numbers FX,FY,CX,CY") from None
        return _checked(Intrinsics(fx, fy, cx, cy), text)
    path = Path(text)
    if path.suffix.lower() == ".json" or path.exists():
        return load_intrinsics_json(path)
    raise InputError(f"intrinsics {text!r}: not a preset ({', '.join(PRESETS)}), "
                     "not FX,FY,CX,CY and not a JSON file")


def load_intrinsics_json(path: Path) -> Intrinsics:
    """Read {"fx", "fy", "cx", "cy", optional "width", "height"} from a JSON file."""
    from .safeio import read_json

    data = read_json(path, "intrinsics file")
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object with fx, fy, cx, cy")
    try:
        values = {k: float(data[k]) for k in ("fx", "fy", "cx", "cy")}
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{path}: needs numeric fx, fy, cx, cy") from None
    size = {}
    for k in ("width", "height"):
        value = data.get(k)
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value) \
                or not 0 < value <= 100_000:
            raise InputError(f"{path}: {k} must be a positive whole number of pixels, not {value!r}")
        size[k] = int(value)
    return _checked(Intrinsics(**values, **size), str(path))


def sidecar_path(scan_path: Path) -> Path:
    """`scan.png` -> `scan.intrinsics.json`: the file used automatically when present."""
    scan_path = Path(scan_path)
    return scan_path.with_name(scan_path.stem + ".intrinsics.json")


def resolve_intrinsics(option: str | None, scan_path: Path | None) -> tuple[Intrinsics, str]:
    """The explicit option, else the scan's sidecar file, else a point cloud's own camera
    (`pointcloud.cloud_camera`), else the Kinect v1 preset; with where they came from ("--intrinsics kinect-v2", "sidecar scan.intrinsics.json", "preset kinect-v1")."""
    if option:
        return parse_intrinsics(option), f"--intrinsics {option}"
    if scan_path is not None and os.path.isfile(sidecar_path(scan_path)):  # False on any OSError
        return load_intrinsics_json(sidecar_path(scan_path)), f"sidecar {sidecar_path(scan_path)}"
    if scan_path is not None and Path(scan_path).suffix.lower() in (".pcd", ".ply") \
            and os.path.isfile(scan_path):
        from .pointcloud import cloud_intrinsics

        return cloud_intrinsics(scan_path)  # its own camera, else Kinect v1 (cloud_camera)
    return KINECT_V1, DEFAULT_SOURCE


def _checked(k: Intrinsics, source: str) -> Intrinsics:
    if not (k.fx > 0 and k.fy > 0 and np.isfinite([k.fx, k.fy, k.cx, k.cy]).all()):
        raise InputError(f"{source}: focal lengths must be positive and all values finite")
    return k


def pixel_rays(k: Intrinsics, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Ray directions with z = 1 for pixels (u column, v row): depth z along them is t = z. (n, 3)."""
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    return np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], axis=-1)


def backproject(k: Intrinsics, u: np.ndarray, v: np.ndarray, z_mm: np.ndarray) -> np.ndarray:
    """Camera-frame points (n, 3) in mm of pixels (u, v) with depth z_mm."""
    return pixel_rays(k, u, v) * np.asarray(z_mm, dtype=np.float64)[..., None]


def project(k: Intrinsics, points_mm: np.ndarray) -> np.ndarray:
    """Pixel coordinates (n, 2) as (u, v) of camera-frame points (n, 3); z must be positive."""
    p = np.asarray(points_mm, dtype=np.float64)
    z = p[..., 2]
    return np.stack([k.fx * p[..., 0] / z + k.cx, k.fy * p[..., 1] / z + k.cy], axis=-1)
