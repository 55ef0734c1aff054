"""Pose of a model instance in the camera: X_cam = scale * R(rx, ry, rz) * B * X_model + t."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# The fixed turn B: model files have y up and the face toward +z; the camera has y down and looks
# along +z. Half a turn about x makes the face look back at the camera, the right way up.
MODEL_TO_CAMERA = np.diag([1.0, -1.0, -1.0])


def rotation_matrix(rx_deg: float, ry_deg: float, rz_deg: float) -> np.ndarray:
    """R = Rz @ Ry @ Rx for rotations about the camera's x, y, z axes in degrees."""
    ax, ay, az = np.radians([rx_deg, ry_deg, rz_deg])
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def euler_from_matrix(r: np.ndarray) -> tuple[float, float, float]:
    """Inverse of rotation_matrix: (rx, ry, rz) in degrees, ry in [-90, 90]."""
    ry = np.arcsin(np.clip(-r[2, 0], -1.0, 1.0))
    rx = np.arctan2(r[2, 1], r[2, 2])
    rz = np.arctan2(r[1, 0], r[0, 0])
    return tuple(float(a) for a in np.degrees([rx, ry, rz]))


@dataclass(frozen=True)
class Pose:
    """Rotation about the camera's x, y, z (degrees), translation (mm), isotropic scale."""

    rotation_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    translation_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    scale: float = 1.0

    @property
    def rotation(self) -> np.ndarray:
        return rotation_matrix(*self.rotation_deg)

    @property
    def linear(self) -> np.ndarray:
        """The 3x3 part scale * R * B applied to model points."""
        return self.scale * self.rotation @ MODEL_TO_CAMERA

    def apply(self, model_points_mm: np.ndarray) -> np.ndarray:
        """Model-frame points (n, 3) mm -> camera-frame points (n, 3) mm."""
        return np.asarray(model_points_mm) @ self.linear.T + np.asarray(self.translation_mm)

    def matrix(self) -> np.ndarray:
        """4x4 homogeneous model-to-camera transform."""
        m = np.eye(4)
        m[:3, :3] = self.linear
        m[:3, 3] = self.translation_mm
        return m

    @classmethod
    def from_rotation(cls, rotation: np.ndarray, translation_mm, scale: float = 1.0) -> "Pose":
        """From a camera-frame rotation matrix R (without B)."""
        return cls(euler_from_matrix(rotation), tuple(float(t) for t in translation_mm), float(scale))

    def to_dict(self) -> dict:
        return {"rotation_deg": list(self.rotation_deg), "translation_mm": list(self.translation_mm),
                "scale": self.scale}

    @classmethod
    def from_dict(cls, d: dict) -> "Pose":
        return cls(tuple(map(float, d["rotation_deg"])), tuple(map(float, d["translation_mm"])),
                   float(d.get("scale", 1.0)))
