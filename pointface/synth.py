"""A Kinect v1 simulator: depth maps of model faces with the sensor's noise, quantisation and holes."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import KINECT_V1, Intrinsics, project
from .mesh import vertex_normals
from .models import MorphableModel
from .pose import Pose
from .render import pixel_grid, DepthRenderer

# Kinect v1 disparity geometry (FORMATS.md): 1/8-pixel disparity steps, ~75 mm baseline, ~580 px.
BASELINE_MM = 75.0
DISPARITY_FOCAL_PX = 580.0
DISPARITY_STEP_PX = 1.0 / 8.0
BACKGROUND_MM = 1800.0  # a wall behind the person, outside any sensible depth band


@dataclass(frozen=True)
class SensorModel:
    """What the simulated sensor does to the true depth; all on by default."""

    noise: bool = True
    quantise: bool = True
    holes: bool = True
    background: bool = True


def axial_noise_mm(z_mm: np.ndarray) -> np.ndarray:
    """Nguyen, Izadi and Lovell (2012): sigma_z = 1.2 + 1.9 (z - 0.4)^2 mm, z in metres."""
    z = np.asarray(z_mm) / 1000.0
    return 1.2 + 1.9 * (z - 0.4) ** 2


def quantise_disparity(z_mm: np.ndarray) -> np.ndarray:
    """Depth as the Kinect reports it: from disparity rounded to 1/8 pixel."""
    disparity = DISPARITY_FOCAL_PX * BASELINE_MM / z_mm
    steps = np.round(disparity / DISPARITY_STEP_PX) * DISPARITY_STEP_PX
    return DISPARITY_FOCAL_PX * BASELINE_MM / steps


def random_pose(model: MorphableModel, shape_mm: np.ndarray, intrinsics: Intrinsics,
                rng: np.random.Generator, nose_depth_mm=(715.0, 740.0)) -> Pose:
    """A frontal-ish pose with the nose tip at the given depth near the image centre."""
    rotation = (rng.uniform(-12, 12), rng.uniform(-20, 20), rng.uniform(-8, 8))
    base = Pose(rotation, (0.0, 0.0, 0.0), 1.0)
    z = rng.uniform(*nose_depth_mm)
    u = intrinsics.cx + rng.uniform(-40, 40)
    v = intrinsics.cy + rng.uniform(-30, 30)
    target = np.array([(u - intrinsics.cx) * z / intrinsics.fx, (v - intrinsics.cy) * z / intrinsics.fy, z])
    t = target - base.apply(shape_mm[model.nose_tip][None])[0]
    return Pose(tuple(float(r) for r in rotation), tuple(float(x) for x in t), 1.0)


def synthesize(model: MorphableModel, *, rng: np.random.Generator, coefficients=None,
               expression=None, pose: Pose | None = None, intrinsics: Intrinsics = KINECT_V1,
               hair_mm: float = 0.0, sensor: SensorModel = SensorModel()
               ) -> tuple[np.ndarray, dict]:
    """Simulate one scan. Returns the depth image (H, W) uint16 mm (0 = no data) and the truth.

    coefficients : shape coefficients in sigmas (default: every component drawn from N(0, 1),
        clipped to +-3); pose : default `random_pose`; hair_mm : thickness of hair over the
        forehead and crown (0 = none).
    """
    if coefficients is None:
        coefficients = np.clip(rng.standard_normal(model.n_components), -3, 3)
    coefficients = np.asarray(coefficients, dtype=np.float64)
    shape = model.instance(coefficients, expression)
    if pose is None:
        pose = random_pose(model, shape, intrinsics, rng)
    height, width = intrinsics.height or 480, intrinsics.width or 640
    cam = pose.apply(shape)
    u, v = pixel_grid(intrinsics, (height, width))
    renderer = DepthRenderer(intrinsics, u, v)
    depth, normals = renderer.render(cam, model.triangles, normals=True)
    if hair_mm > 0:
        # Hair: the scalp pushed outward above a hairline a little over the brows.
        n_model = vertex_normals(shape, model.triangles)
        hairline = shape[model.nose_tip, 1] + 50.0
        ramp = np.clip((shape[:, 1] - hairline) / 15.0, 0.0, 1.0)
        lumps = 1.0 + 0.3 * np.sin(shape[:, 0] / 7.0) * np.sin(shape[:, 2] / 9.0)
        hair = pose.apply(shape + (hair_mm * ramp * lumps)[:, None] * n_model)
        hair_depth = renderer.render(hair, model.triangles)
        depth = np.fmin(depth, hair_depth)
    rays = np.stack([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy,
                     np.ones(len(u))], axis=1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    cos_incidence = np.abs(np.sum(np.nan_to_num(normals) * rays, axis=1))
    hit = np.isfinite(depth)
    if sensor.noise:
        sigma = axial_noise_mm(np.nan_to_num(depth, nan=1000.0)) / np.sqrt(np.clip(cos_incidence, 0.25, 1))
        depth = depth + rng.standard_normal(len(depth)) * sigma
    image = np.where(hit, depth, BACKGROUND_MM if sensor.background else 0.0).reshape(height, width)
    if sensor.quantise:
        image = np.where(image > 0, quantise_disparity(np.maximum(image, 1.0)), 0.0)
    if sensor.holes:
        image = _punch_holes(image, cos_incidence.reshape(height, width), hit.reshape(height, width), rng)
    scan = np.clip(np.round(image), 0, 65535).astype(np.uint16)
    landmarks_px = {name: [float(x) for x in project(intrinsics, cam[i][None])[0]]
                    for name, i in model.landmarks.items()}
    truth = {
        "model": {"name": model.name, "source": model.source, "fingerprint": model.fingerprint},
        "shape_coefficients": coefficients.tolist(),
        "expression_coefficients": [] if expression is None else list(map(float, expression)),
        "pose": pose.to_dict(),
        "intrinsics": intrinsics.to_dict(),
        "hair_mm": float(hair_mm),
        "sensor": sensor.__dict__,
        "landmarks_px": landmarks_px,
    }
    return scan, truth


def _punch_holes(image: np.ndarray, cos_incidence: np.ndarray, hit: np.ndarray,
                 rng: np.random.Generator) -> np.ndarray:
    """Kinect-like missing data: grazing surfaces, the projector's shadow at depth edges and a few
    random dark patches on the face."""
    from scipy.ndimage import binary_dilation, maximum_filter, minimum_filter

    out = image.copy()
    out[hit & (cos_incidence < 0.2)] = 0
    jump = (maximum_filter(image, 3) - minimum_filter(image, 3)) > 30.0
    shadow = binary_dilation(jump, iterations=1) & (rng.random(image.shape) < 0.7)
    out[shadow] = 0
    rows, cols = np.nonzero(hit)
    if len(rows):
        for _ in range(rng.integers(2, 6)):
            i = rng.integers(len(rows))
            r = rng.uniform(1.5, 4.0)
            yy, xx = np.ogrid[:image.shape[0], :image.shape[1]]
            out[(yy - rows[i]) ** 2 + (xx - cols[i]) ** 2 <= r * r] = 0
    return out
