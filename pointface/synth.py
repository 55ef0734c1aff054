"""A Kinect simulator: depth maps of model faces with the sensor's noise, quantisation and holes.

`synthesize` without a `Scene` is the original Kinect v1 simulator (a head alone in front of an
1800 mm background). With a `Scene` it builds a harder frame than most real ones: a neck and torso,
a wall or a chair, a fringe, a beard, glasses, a hand over the face, mixed ("flying") pixels at depth
edges, the v1 projector's shadow, or a Kinect v2 (time of flight) instead. `synthesize_non_face`
makes frames with no face at all, for testing that a fitter refuses them.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .camera import KINECT_V1, Intrinsics, project
from .mesh import vertex_normals
from .models import MorphableModel
from .models.base import NOSE_ANCHOR
from .pose import MODEL_TO_CAMERA, Pose, rotation_matrix
from .render import pixel_grid, DepthRenderer

# Kinect v1 disparity geometry (FORMATS.md): 1/8-pixel disparity steps, ~75 mm baseline, ~580 px.
BASELINE_MM = 75.0
DISPARITY_FOCAL_PX = 580.0
DISPARITY_STEP_PX = 1.0 / 8.0
BACKGROUND_MM = 1800.0  # a wall behind the person, outside any sensible depth band

CAMERAS = ("kinect-v1", "kinect-v2")
BACKDROPS = ("none", "wall", "chair")
NON_FACE_KINDS = ("wall", "ball", "torso", "room")
MAX_RANGE_MM = {"kinect-v1": 4000.0, "kinect-v2": 4500.0}  # beyond this the sensors report 0
EDGE_JUMP_MM = 40.0        # a depth step this large within 3x3 pixels is a depth discontinuity
V2_FLYING_SHARE = 0.2      # time of flight mixes the returns of every edge: never none
SHADOW_TOLERANCE_PX = 0.25  # projector columns closer than this count as the same ray
NECK_RADIUS_MM = 55.0
TORSO_SEMI_AXES_MM = (190.0, 330.0, 110.0)  # 380 wide, 220 deep; 660 tall, most of it off-image
TORSO_YAW_SHARE = 0.4      # the shoulders follow a turn of the head only partly
CHAIR_SEMI_AXES_MM = (225.0, 250.0, 35.0)   # a chair back 450 wide, 500 tall, 70 thick
HAND_SEMI_AXES_MM = (45.0, 90.0, 15.0)      # a hand 90 x 180 x 30 mm
GLASSES_TUBE_MM = 2.0      # rims, bridge and temples 4 mm thick
# Where the geometric guesses sit relative to the nose tip (model frame, mm) when a model has no
# such landmark; the left side is the mirror image (x -> -x). Averages of the default and ICT heads.
LANDMARK_GUESS_MM = {"eye_outer_right": (-44.0, 35.0, -45.0), "eye_inner_right": (-17.0, 33.0, -35.0),
                     "eye_inner_left": (17.0, 33.0, -35.0), "eye_outer_left": (44.0, 35.0, -45.0),
                     "mouth_right": (-25.0, -38.0, -32.0), "mouth_left": (25.0, -38.0, -32.0)}
# Independent random streams of the scene's parts, drawn in this fixed order whatever is switched
# on: turning the beard on must not move the wall, so that ablations compare like with like.
_PARTS = ("body", "backdrop", "fringe", "beard", "glasses", "hand")


@dataclass(frozen=True)
class SensorModel:
    """What the simulated sensor does to the true depth; all on by default."""

    noise: bool = True
    quantise: bool = True
    holes: bool = True
    background: bool = True


@dataclass(frozen=True)
class Scene:
    """What surrounds the face in a `synthesize` frame; every default means "off".

    camera : "kinect-v1" (structured light: Nguyen 2012 noise, 1/8-px disparity steps, the
        projector's shadow beside depth edges) or "kinect-v2" (time of flight: 1.0-1.5 mm noise, no
        disparity steps, always some flying pixels); the intrinsics are passed separately.
    torso : a neck and the shoulders and chest below the head.
    backdrop : "none" (the 1800 mm background of `SensorModel.background`), "wall" (a plane
        300-900 mm behind the nose tip, slightly tilted) or "chair" (a wall and a chair back behind
        the shoulders, touching the torso's back).
    flying_pixels : share (0..1) of the pixels along depth discontinuities whose depth is a mix of
        the near and the far side.
    fringe_mm : hair over the forehead down to the brows, with a ragged lower edge (0 = none).
    beard_mm : hair over chin, jaw and cheeks below the mouth corners (0 = none).
    glasses : a frame 12-18 mm in front of the eye corners; the lenses are holes on half the draws.
    hand : a 90 x 180 x 30 mm hand 20-60 mm in front of a cheek, the mouth or the chin; its
        width often reaches over the nose tip too (benchmarks/hard_sim.py reports the frames
        whose nose tip the camera does not see apart).
    """

    camera: str = "kinect-v1"
    torso: bool = False
    backdrop: str = "none"
    flying_pixels: float = 0.0
    fringe_mm: float = 0.0
    beard_mm: float = 0.0
    glasses: bool = False
    hand: bool = False

    def __post_init__(self):
        if self.camera not in CAMERAS:
            raise ValueError(f"camera {self.camera!r}: expected one of {', '.join(CAMERAS)}")
        if self.backdrop not in BACKDROPS:
            raise ValueError(f"backdrop {self.backdrop!r}: expected one of {', '.join(BACKDROPS)}")
        if not 0.0 <= self.flying_pixels <= 1.0:
            raise ValueError(f"flying_pixels {self.flying_pixels}: a share between 0 and 1")
        if self.fringe_mm < 0 or self.beard_mm < 0:
            raise ValueError("fringe_mm and beard_mm are thicknesses: not negative")


def axial_noise_mm(z_mm: np.ndarray) -> np.ndarray:
    """Nguyen, Izadi and Lovell (2012): sigma_z = 1.2 + 1.9 (z - 0.4)^2 mm, z in metres."""
    z = np.asarray(z_mm) / 1000.0
    return 1.2 + 1.9 * (z - 0.4) ** 2


def tof_noise_mm(z_mm: np.ndarray) -> np.ndarray:
    """Kinect v2 axial sigma (mm) at frontal incidence: 1.0 mm up to 0.5 m, then +0.5 mm per metre
    (the returned light, and so the phase's precision, falls with distance)."""
    z = np.asarray(z_mm) / 1000.0
    return 1.0 + 0.5 * np.clip(z - 0.5, 0.0, None)


def quantise_disparity(z_mm: np.ndarray) -> np.ndarray:
    """Depth as the Kinect reports it: from disparity rounded to 1/8 pixel."""
    disparity = DISPARITY_FOCAL_PX * BASELINE_MM / z_mm
    steps = np.round(disparity / DISPARITY_STEP_PX) * DISPARITY_STEP_PX
    return DISPARITY_FOCAL_PX * BASELINE_MM / steps


def random_pose(model: MorphableModel, shape_mm: np.ndarray, intrinsics: Intrinsics,
                rng: np.random.Generator, nose_depth_mm=(715.0, 740.0), *,
                yaw_deg=(-20.0, 20.0), pitch_deg=(-12.0, 12.0), roll_deg=(-8.0, 8.0)) -> Pose:
    """A pose with the nose tip at a depth drawn from nose_depth_mm (mm) near the image centre.

    yaw_deg, pitch_deg, roll_deg : (low, high) ranges of the rotations about the camera's y, x, z
    axes in degrees; the defaults give the frontal-ish poses of the original benchmarks, and the
    draws keep their order (pitch, yaw, roll) so that a seed gives the same pose as it always did.
    """
    rotation = (rng.uniform(*pitch_deg), rng.uniform(*yaw_deg), rng.uniform(*roll_deg))
    base = Pose(rotation, (0.0, 0.0, 0.0), 1.0)
    z = rng.uniform(*nose_depth_mm)
    u = intrinsics.cx + rng.uniform(-40, 40)
    v = intrinsics.cy + rng.uniform(-30, 30)
    target = np.array([(u - intrinsics.cx) * z / intrinsics.fx, (v - intrinsics.cy) * z / intrinsics.fy, z])
    # The anchor, not the tip landmark: the scenes stay those of the earlier benchmarks.
    t = target - base.apply(shape_mm[model.nose_anchor][None])[0]
    return Pose(tuple(float(r) for r in rotation), tuple(float(x) for x in t), 1.0)


def random_scene(rng: np.random.Generator, camera: str = "kinect-v1") -> Scene:
    """A hard scene: a torso, a random backdrop, 30-60 % flying pixels, and a fringe, a beard,
    glasses and a hand each with probability 0.3. Always the same number of draws."""
    backdrop = str(rng.choice(BACKDROPS, p=[0.1, 0.45, 0.45]))
    flying = rng.uniform(0.3, 0.6)
    fringe = rng.uniform(8.0, 20.0) if rng.random() < 0.3 else 0.0
    beard = rng.uniform(6.0, 18.0) if rng.random() < 0.3 else 0.0
    glasses, hand = rng.random() < 0.3, rng.random() < 0.3
    return Scene(camera=camera, torso=True, backdrop=backdrop, flying_pixels=float(flying),
                 fringe_mm=float(fringe), beard_mm=float(beard), glasses=bool(glasses),
                 hand=bool(hand))


def synthesize(model: MorphableModel, *, rng: np.random.Generator, coefficients=None,
               expression=None, pose: Pose | None = None, intrinsics: Intrinsics = KINECT_V1,
               hair_mm: float = 0.0, sensor: SensorModel = SensorModel(),
               scene: Scene | None = None, smile_mm: float = 0.0) -> tuple[np.ndarray, dict]:
    """Simulate one scan. Returns the depth image (H, W) uint16 mm (0 = no data) and the truth.

    coefficients : shape coefficients in sigmas (default: every component drawn from N(0, 1),
        clipped to +-3); pose : default `random_pose`; hair_mm : thickness of hair over the
        forehead and crown (0 = none); scene : what surrounds the face (None: the head alone, the
        original simulator, draw for draw); smile_mm : how far `smile_offsets` draws the mouth
        corners (0 = not at all): an expression no model here can make.
    The truth has the model, coefficients, pose, intrinsics, the landmarks' pixels
    (`landmarks_px`, name -> [u, v]) and the camera-frame nose tip (`nose_tip_mm`); with a scene
    also its fields (`scene`) and what was drawn for it (`scene_draws`).
    """
    if not (np.isfinite(smile_mm) and smile_mm >= 0):
        raise ValueError(f"smile_mm {smile_mm}: a finite distance, not negative")
    if coefficients is None:
        coefficients = np.clip(rng.standard_normal(model.n_components), -3, 3)
    coefficients = np.asarray(coefficients, dtype=np.float64)
    shape = model.instance(coefficients, expression)
    if pose is None:  # placed by the face without the smile: a smile does not move the head
        pose = random_pose(model, shape, intrinsics, rng)
    if smile_mm:
        shape = shape + smile_offsets(model, shape, smile_mm)
    height, width = intrinsics.height or 480, intrinsics.width or 640
    cam = pose.apply(shape)
    u, v = pixel_grid(intrinsics, (height, width))
    renderer = DepthRenderer(intrinsics, u, v)
    if scene is None:
        depth, normals = renderer.render(cam, model.triangles, normals=True)
        if hair_mm > 0:
            # Hair: the scalp pushed outward above a hairline a little over the brows.
            n_model = vertex_normals(shape, model.triangles)
            hair = pose.apply(shape + _hair_offsets(model, shape, hair_mm)[:, None] * n_model)
            hair_depth = renderer.render(hair, model.triangles)
            depth = np.fmin(depth, hair_depth)
        cos_incidence = _cos_incidence(normals, intrinsics, u, v)
        hit = np.isfinite(depth)
        if sensor.noise:
            sigma = axial_noise_mm(np.nan_to_num(depth, nan=1000.0)) / np.sqrt(np.clip(cos_incidence, 0.25, 1))
            depth = depth + rng.standard_normal(len(depth)) * sigma
        image = np.where(hit, depth, BACKGROUND_MM if sensor.background else 0.0).reshape(height, width)
        if sensor.quantise:
            image = np.where(image > 0, quantise_disparity(np.maximum(image, 1.0)), 0.0)
        if sensor.holes:
            image = _punch_holes(image, cos_incidence.reshape(height, width), hit.reshape(height, width), rng)
    else:
        image, draws = _scene_image(model, shape, pose, intrinsics, renderer, (u, v), hair_mm,
                                    sensor, scene, rng)
    scan = np.clip(np.round(image), 0, 65535).astype(np.uint16)
    # The anchor is the fit's own point, not a landmark anyone labels: a truth file stays usable
    # as --landmarks with models that have none.
    landmarks_px = {name: [float(x) for x in project(intrinsics, cam[i][None])[0]]
                    for name, i in model.landmarks.items() if name != NOSE_ANCHOR}
    truth = {
        "model": {"name": model.name, "source": model.source, "fingerprint": model.fingerprint},
        "shape_coefficients": coefficients.tolist(),
        "expression_coefficients": [] if expression is None else list(map(float, expression)),
        "pose": pose.to_dict(),
        "intrinsics": intrinsics.to_dict(),
        "hair_mm": float(hair_mm),
        "smile_mm": float(smile_mm),
        "sensor": sensor.__dict__,
        "landmarks_px": landmarks_px,
        "nose_tip_mm": [float(x) for x in cam[model.nose_tip]],
    }
    if scene is not None:
        truth["scene"] = asdict(scene)
        truth["scene_draws"] = draws
    return scan, truth


def synthesize_non_face(kind: str, *, rng: np.random.Generator, intrinsics: Intrinsics = KINECT_V1,
                        camera: str = "kinect-v1") -> np.ndarray:
    """A depth image (H, W) uint16 mm (0 = no data) that contains no face, with the sensor's noise,
    holes and flying pixels. kind:

    "wall" : a plane 0.6-1.5 m away on the optical axis, tilted up to 20 deg (x) and 30 deg (y);
    "ball" : a head-sized sphere (radius 80-100 mm) 0.6-1.0 m away, a wall 300-900 mm behind it;
    "torso" : a neck and torso without a head, in front of a wall;
    "room" : an empty room seen from 0.7-1.3 m above the floor: floor, back and side wall, and a
        box or a table.
    """
    if kind not in NON_FACE_KINDS:
        raise ValueError(f"kind {kind!r}: expected one of {', '.join(NON_FACE_KINDS)}")
    if camera not in CAMERAS:
        raise ValueError(f"camera {camera!r}: expected one of {', '.join(CAMERAS)}")
    height, width = intrinsics.height or 480, intrinsics.width or 640
    u, v = pixel_grid(intrinsics, (height, width))
    meshes = {"wall": _wall_scene, "ball": _ball_scene, "torso": _headless_scene,
              "room": _room_scene}[kind](intrinsics, rng)
    depth, normals = DepthRenderer(intrinsics, u, v).render(*_merge(meshes), normals=True)
    depth = depth.reshape(height, width)
    cos_incidence = _cos_incidence(normals, intrinsics, u, v).reshape(height, width)
    image = _sense(depth, cos_incidence, intrinsics=intrinsics, camera=camera,
                   flying=rng.uniform(0.3, 0.6), sensor=SensorModel(), rng=rng,
                   patch_mask=np.isfinite(depth))
    return np.clip(np.round(image), 0, 65535).astype(np.uint16)


# ---- the original simulator's pieces ------------------------------------------------------------

def smile_offsets(model: MorphableModel, shape: np.ndarray, amount_mm: float) -> np.ndarray:
    """Offsets (n, 3) mm of a smile: each mouth corner drawn up, out and back by about amount_mm (the
    skin within about 15 mm following), the cheek above it pushed forward by a third of that.
    Real faces smile in nearly every expression cycle (kinect2-faces); the models here cannot
    (ICT-FaceKit's subset has jawOpen and blinks), so the fit meets a lower face it cannot follow."""
    face = _face_anchors(model, shape)
    nose = face.points["nose_tip"]
    offsets = np.zeros_like(shape)
    for name in ("mouth_right", "mouth_left"):
        corner = face.points[name]
        side = np.sign(corner[0] - nose[0]) or 1.0
        pull = np.array([0.6 * side, 0.6, -0.5])
        offsets += (amount_mm * np.exp(-np.sum((shape - corner) ** 2, axis=1) / (2 * 15.0 ** 2))[:, None]
                    * pull / np.linalg.norm(pull))
        cheek = corner + np.array([12.0 * side, 22.0, 0.0])
        offsets[:, 2] += amount_mm / 3 * np.exp(-np.sum((shape[:, :2] - cheek[:2]) ** 2, axis=1)
                                                / (2 * 18.0 ** 2))
    # Only the face's front: the back of the head, at the same x and y, stays where it is.
    offsets[shape[:, 2] < nose[2] - 80.0] = 0.0
    return offsets


def _hair_offsets(model: MorphableModel, shape: np.ndarray, hair_mm: float) -> np.ndarray:
    """Per-vertex thickness (n,) mm of hair over the forehead and crown, above a hairline 50 mm
    over the nose tip, with gentle lumps."""
    hairline = shape[model.nose_anchor, 1] + 50.0
    ramp = np.clip((shape[:, 1] - hairline) / 15.0, 0.0, 1.0)
    lumps = 1.0 + 0.3 * np.sin(shape[:, 0] / 7.0) * np.sin(shape[:, 2] / 9.0)
    return hair_mm * ramp * lumps


def _cos_incidence(normals: np.ndarray, intrinsics: Intrinsics, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """|cos| of the angle (n,) between each pixel's ray and the surface normal hit (0 on a miss)."""
    rays = np.stack([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy,
                     np.ones(len(u))], axis=1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    return np.abs(np.sum(np.nan_to_num(normals) * rays, axis=1))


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
    _dark_patches(out, hit, rng)
    return out


def _dark_patches(out: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> None:
    """Zero 2-5 discs of radius 1.5-4 px centred on random pixels of mask (H, W), in place: dark or
    shiny spots that return no pattern."""
    rows, cols = np.nonzero(mask)
    if len(rows):
        for _ in range(rng.integers(2, 6)):
            i = rng.integers(len(rows))
            r = rng.uniform(1.5, 4.0)
            yy, xx = np.ogrid[:out.shape[0], :out.shape[1]]
            out[(yy - rows[i]) ** 2 + (xx - cols[i]) ** 2 <= r * r] = 0


# ---- the sensor of scene frames -----------------------------------------------------------------

def _sense(depth: np.ndarray, cos_incidence: np.ndarray, *, intrinsics: Intrinsics, camera: str,
           flying: float, sensor: SensorModel, rng: np.random.Generator, patch_mask: np.ndarray,
           lens_mask: np.ndarray | None = None) -> np.ndarray:
    """What a Kinect makes of the true depth (H, W) mm (NaN: nothing there) seen at |cos incidence|
    (H, W): mixed pixels at depth edges, axial noise, v1 disparity steps, then holes (grazing
    surfaces, the v1 projector's shadow and edge dropouts, dark patches on patch_mask, lenses on
    lens_mask, beyond the range). Returns float (H, W) mm, 0 = no data."""
    from scipy.ndimage import maximum_filter, minimum_filter

    v1 = camera == "kinect-v1"
    hit = np.isfinite(depth)
    near = minimum_filter(np.where(hit, depth, np.inf), 3)
    far = maximum_filter(np.where(hit, depth, -np.inf), 3)
    # Only steps between two surfaces: light from nothing cannot mix into a pixel.
    edge = hit & (far - near > EDGE_JUMP_MM)
    z = depth.copy()
    cos = np.where(hit, cos_incidence, 1.0)
    share = flying if v1 else max(flying, V2_FLYING_SHARE)
    if share > 0:
        # A pixel's footprint straddles the edge: ToF averages the two returns' phases, the v1
        # correlation window the two patterns, so the depth lands anywhere in between.
        mixed = edge & (rng.random(z.shape) < share)
        w = rng.uniform(0.1, 0.9, z.shape)
        z[mixed] = (near + w * (far - near))[mixed]
        cos[mixed] = 1.0  # no surface of its own: give it the noise of a frontal one
    shadow = _projector_shadow(depth, intrinsics) if v1 else None
    if sensor.noise:
        if v1:
            sigma = axial_noise_mm(z) / np.sqrt(np.clip(cos, 0.25, 1))
        else:
            # ToF precision follows the returned amplitude, which falls only as cos: a mild rise.
            sigma = tof_noise_mm(z) / np.sqrt(np.clip(cos, 0.5, 1))
        z = z + rng.standard_normal(z.shape) * np.nan_to_num(sigma)
    image = np.nan_to_num(z, nan=0.0)
    if v1 and sensor.quantise:
        image = np.where(image > 0, quantise_disparity(np.maximum(image, 1.0)), 0.0)
    if not sensor.holes:
        return image
    image[hit & (cos < (0.2 if v1 else 0.15))] = 0
    if v1:
        image[shadow] = 0
        # The correlation window straddling an edge often matches nothing at all.
        image[edge & (rng.random(z.shape) < 0.3)] = 0
    _dark_patches(image, patch_mask, rng)
    if lens_mask is not None:
        image[lens_mask] = 0
    image[image > MAX_RANGE_MM[camera]] = 0
    return image


def _projector_shadow(depth: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Pixels (H, W) bool that the Kinect v1 projector, BASELINE_MM to the camera's +x, cannot light.

    Rows are epipolar lines: the pixel in column u at depth z is lit by projector column
    u - fx * b / z. Along one projector ray only the nearest surface is lit, and a nearer surface
    further right has the larger disparity: a pixel is in shadow when some pixel to its right maps
    to the same or a smaller projector column. This makes the band of holes to the left of a head
    in front of a wall (about 29 px for 750 mm against 1500 mm) and the slivers beside a nose.
    """
    cols = np.arange(depth.shape[1], dtype=np.float64)[None, :]
    hit = np.isfinite(depth)
    column = np.where(hit, cols - intrinsics.fx * BASELINE_MM / np.where(hit, depth, 1.0), np.inf)
    ahead = np.minimum.accumulate(column[:, ::-1], axis=1)[:, ::-1]  # min over u' >= u
    right = np.full_like(column, np.inf)
    right[:, :-1] = ahead[:, 1:]                                     # min over u' > u
    return hit & (column > right + SHADOW_TOLERANCE_PX)


# ---- scene frames -------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class _Face:
    """Model-frame anchors of one face instance (mm; y up, face toward +z), from the landmarks or,
    where a model lacks them, from geometric guesses snapped to the surface.

    points : name -> (3,) for nose_tip, eye_{outer,inner}_{right,left}, mouth_{right,left}
    skin : (m, 3) the vertices that some triangle uses
    chin : (3,) the chin's most forward midline point; menton_y : height of the chin's underside
    neck_z : depth of the neck's axis
    """

    points: dict
    skin: np.ndarray
    chin: np.ndarray
    menton_y: float
    neck_z: float

    @property
    def eye_y(self) -> float:
        return float(np.mean([self.points[k][1] for k in self.points if k.startswith("eye")]))

    @property
    def mouth_y(self) -> float:
        return float((self.points["mouth_right"][1] + self.points["mouth_left"][1]) / 2)


def _face_anchors(model: MorphableModel, shape: np.ndarray) -> _Face:
    """The `_Face` of an instance shape (n, 3) mm of model."""
    used = np.zeros(len(shape), bool)
    used[np.asarray(model.triangles).ravel()] = True
    skin = shape[used]
    nose = shape[model.nose_anchor]
    front = skin[skin[:, 2] > nose[2] - 80.0]
    points = {"nose_tip": nose}
    for name, offset in LANDMARK_GUESS_MM.items():
        if name in model.landmarks:
            points[name] = shape[model.landmarks[name]]
        else:  # the skin point nearest the guess in the image plane of a frontal view
            guess = nose[:2] + np.asarray(offset[:2])
            points[name] = front[np.argmin(np.sum((front[:, :2] - guess) ** 2, axis=1))]
    mouth_y = (points["mouth_right"][1] + points["mouth_left"][1]) / 2
    midline = skin[(np.abs(skin[:, 0] - nose[0]) < 5.0) & (skin[:, 2] > nose[2] - 80.0)]
    below = midline[(midline[:, 1] < mouth_y - 12.0) & (midline[:, 1] > mouth_y - 50.0)]
    if len(below):
        chin = below[np.argmax(below[:, 2])]
        # The underside: where the midline has fallen 25 mm back from the chin's front.
        under = midline[(midline[:, 1] < chin[1]) & (midline[:, 2] > chin[2] - 25.0)]
        menton_y = float(under[:, 1].min()) if len(under) else float(chin[1] - 15.0)
    else:
        chin = np.array([nose[0], mouth_y - 35.0, nose[2] - 40.0])
        menton_y = float(chin[1] - 15.0)
    neck = midline[(midline[:, 1] < menton_y - 20.0) & (midline[:, 1] > menton_y - 45.0)]
    # A model with a neck: its front just under the chin; a face-only mask: a guess behind the chin.
    neck_front = float(neck[:, 2].max()) if len(neck) and neck[:, 2].max() < chin[2] - 10 else chin[2] - 35.0
    return _Face(points, skin, chin, menton_y, neck_front - NECK_RADIUS_MM + 3.0)


def _scene_image(model, shape, pose, intrinsics, renderer, pixels, hair_mm, sensor, scene, rng):
    """The `scene` branch of `synthesize`: (image float (H, W) mm, 0 = no data; draws dict)."""
    height, width = intrinsics.height or 480, intrinsics.width or 640
    part = {name: np.random.default_rng(seed)
            for name, seed in zip(_PARTS, rng.integers(0, 2 ** 63 - 1, size=len(_PARTS)))}
    face = _face_anchors(model, shape)
    cam = pose.apply(shape)
    nose_cam = cam[model.nose_anchor]
    layers = [renderer.render(cam, model.triangles, normals=True)]
    draws = {}

    # Hair, fringe and beard: one shell over the skin, each vertex pushed out by the thickest.
    n_model = vertex_normals(shape, model.triangles)
    if n_model[model.nose_anchor, 2] < 0:
        n_model = -n_model  # inward winding (BFM 2009): hair must grow outward all the same
    shell = np.zeros(len(shape))
    if hair_mm > 0:
        shell = np.maximum(shell, _hair_offsets(model, shape, hair_mm))
    if scene.fringe_mm > 0:
        shell = np.maximum(shell, _fringe_offsets(shape, n_model, face, scene.fringe_mm, part["fringe"]))
    if scene.beard_mm > 0:
        shell = np.maximum(shell, _beard_offsets(shape, face, scene.beard_mm, part["beard"]))
    if shell.max() > 0:
        layers.append(renderer.render(pose.apply(shape + shell[:, None] * n_model), model.triangles,
                                      normals=True))

    props, lenses = [], None
    if scene.glasses:
        frame, lens, draws["glasses"] = _glasses(face, part["glasses"])
        props.append(_posed(frame, pose))
        lenses = _posed(lens, pose)
    if scene.hand:
        hand, draws["hand"] = _hand(shape, face, part["hand"])
        props.append(_posed(hand, pose))
    surroundings, more = _surroundings(scene, face, pose, nose_cam, sensor, part)
    props.extend(surroundings)
    draws.update(more)
    if props:
        layers.append(renderer.render(*_merge(props), normals=True))

    depth, normals, label = _nearest(layers)
    depth = depth.reshape(height, width)
    cos_incidence = _cos_incidence(normals, intrinsics, *pixels).reshape(height, width)
    lens_mask = None
    if lenses is not None:
        draws["glasses"]["lens_holes"] = bool(part["glasses"].random() < 0.5)
        if draws["glasses"]["lens_holes"]:
            lens_depth = renderer.render(*lenses).reshape(height, width)
            lens_mask = lens_depth < depth + 1.0  # NaN (no lens there) compares False
    image = _sense(depth, cos_incidence, intrinsics=intrinsics, camera=scene.camera,
                   flying=scene.flying_pixels, sensor=sensor, rng=rng,
                   patch_mask=(label == 0).reshape(height, width), lens_mask=lens_mask)
    return image, draws


def _surroundings(scene: Scene, face: _Face, pose: Pose, nose_cam: np.ndarray, sensor: SensorModel,
                  part: dict):
    """Camera-frame meshes [(vertices, triangles), ...] of the torso and neck, the chair and the
    wall (or the far background) of a scene frame, and what was drawn for them."""
    # The body turns with only part of the head's yaw; it hangs from the head's origin, upright in
    # the camera (the camera is level), and a neck joins it to the inside of the head.
    body_yaw = TORSO_YAW_SHARE * pose.rotation_deg[1]
    body = pose.scale * rotation_matrix(0.0, body_yaw, 0.0) @ MODEL_TO_CAMERA
    nose_x = face.points["nose_tip"][0]
    origin = np.asarray(pose.translation_mm, dtype=np.float64) + body @ [nose_x, 0.0, 0.0]
    top_y = face.menton_y - part["body"].uniform(110.0, 140.0)
    meshes = []
    draws = {"body": {"yaw_deg": float(body_yaw), "shoulders_below_chin_mm": float(face.menton_y - top_y)}}
    if scene.torso:
        neck_top = pose.apply(np.array([[nose_x, face.mouth_y, face.neck_z]]))[0]
        meshes.extend(_torso_and_neck(origin, body, neck_top, top_y, face.neck_z))
    backdrop = part["backdrop"]
    wall_distance = backdrop.uniform(300.0, 900.0)
    tilt = (backdrop.uniform(-8.0, 8.0), backdrop.uniform(-15.0, 15.0))
    if scene.backdrop == "chair":
        chair = _chair(origin, body, top_y, face.neck_z)
        meshes.append(chair)
        # The wall stands behind the chair, not through it.
        wall_distance = max(wall_distance, chair[0][:, 2].max() + 80.0 - nose_cam[2])
    if scene.backdrop in ("wall", "chair"):
        meshes.append(_plane(nose_cam + [0.0, 0.0, wall_distance], tilt))
        draws["wall"] = {"behind_nose_mm": float(wall_distance), "tilt_deg": [float(t) for t in tilt]}
    elif sensor.background:
        # The original far background, but never through a head placed beyond 1.4 m.
        far = max(BACKGROUND_MM, nose_cam[2] + 400.0)
        meshes.append(_plane(np.array([0.0, 0.0, far]), (0.0, 0.0)))
    return meshes, draws


def _nearest(layers):
    """Compose rendered layers [(depth (n,), normals (n, 3)), ...] by nearest depth (the fmin of
    the depths, keeping the normal of the surface seen). Returns depth (n,) NaN where nothing is
    hit, normals (n, 3) and the index of the layer seen (n,); ties go to the earlier layer."""
    depths = np.stack([np.where(np.isnan(d), np.inf, d) for d, _ in layers])
    label = np.argmin(depths, axis=0)
    pixels = np.arange(depths.shape[1])
    depth = depths[label, pixels]
    normals = np.stack([n for _, n in layers])[label, pixels]
    return np.where(np.isinf(depth), np.nan, depth), normals, label


def _fringe_offsets(shape, normals, face: _Face, fringe_mm, rng) -> np.ndarray:
    """Per-vertex thickness (n,) mm of a fringe: hair over the front of the forehead whose lower
    edge hangs in 6 mm strands of random length, from 4 mm over the brows to 6 mm below them
    (the brows taken 12 mm over the eye corners)."""
    x, y = shape[:, 0], shape[:, 1]
    brows = face.eye_y + 12.0
    strand = np.floor((x + 300.0) / 6.0).astype(int)
    length = rng.uniform(0.0, 10.0, size=strand.max() + 1)
    edge = brows + 4.0 - length[strand]  # the longest strands reach 6 mm over the eye corners
    lumps = 0.85 + 0.15 * np.sin(x / 2.3 + rng.uniform(0, 2 * np.pi))
    front = np.clip((normals[:, 2] - 0.15) / 0.3, 0.0, 1.0)  # the forehead, not the temples
    return fringe_mm * np.clip((y - edge) / 3.0, 0.0, 1.0) * front * lumps


def _beard_offsets(shape, face: _Face, beard_mm, rng) -> np.ndarray:
    """Per-vertex thickness (n,) mm of a beard over chin, jaw and cheeks below the mouth corners,
    leaving the lower lip bare, with a ragged upper edge and noisy, lumpy hair."""
    x, y, z = shape.T
    mouth_y = face.mouth_y
    half_mouth = abs(face.points["mouth_left"][0] - face.points["mouth_right"][0]) / 2
    strand = np.floor((x + 300.0) / 4.0).astype(int)
    edge = mouth_y - 2.0 - rng.uniform(0.0, 6.0, size=strand.max() + 1)[strand]
    top = np.clip((edge - y) / 4.0, 0.0, 1.0)
    lip = np.clip((half_mouth - np.abs(x)) / 4.0, 0, 1) * np.clip((y - (mouth_y - 16.0)) / 4.0, 0, 1)
    bottom = np.clip((y - (face.menton_y - 45.0)) / 15.0, 0.0, 1.0)  # under the chin, not the neck
    front = np.clip((z - (face.neck_z + 15.0)) / 25.0, 0.0, 1.0)    # thinning toward the ears
    lumps = np.sin(x / 5.0 + rng.uniform(0, 2 * np.pi)) * np.sin(y / 4.0)
    hair = np.clip(0.7 + 0.2 * lumps + 0.15 * rng.standard_normal(len(x)), 0.0, 1.0)
    return beard_mm * top * (1.0 - lip) * bottom * front * hair


def _glasses(face: _Face, rng):
    """A glasses frame in the model frame: (frame mesh, lens mesh, draws). Two elliptic rims
    around the eyes 12-18 mm in front of the eye corners, a bridge over the nose and temples back
    toward the ears; each mesh is (vertices (m, 3) mm, triangles (t, 3))."""
    p = face.points
    gap = rng.uniform(12.0, 18.0)
    rim_z = max(p[k][2] for k in p if k.startswith("eye")) + gap
    ear_z = face.neck_z + 5.0
    parts, lenses, inner = [], [], []
    for outer, inner_name in (("eye_outer_right", "eye_inner_right"), ("eye_outer_left", "eye_inner_left")):
        o, i = p[outer], p[inner_name]
        side = np.sign(o[0] - i[0]) or 1.0  # +1 toward the subject's left (model +x)
        a = abs(o[0] - i[0]) / 2 + 8.0
        b = 0.7 * a
        cx, cy = (o[0] + i[0]) / 2, (o[1] + i[1]) / 2 + 1.0
        t = np.linspace(0.0, 2 * np.pi, 32, endpoint=False)
        rim = np.stack([cx + a * np.cos(t), cy + b * np.sin(t), np.full_like(t, rim_z)], axis=1)
        parts.append(_tube(rim, GLASSES_TUBE_MM, closed=True))
        lenses.append(_disc((cx, cy, rim_z - 0.5), a - 1.0, b - 1.0))
        hinge = np.array([cx + side * a, cy + 0.3 * b, rim_z])
        parts.append(_tube(_temple(face, hinge, side, ear_z), GLASSES_TUBE_MM))
        inner.append(np.array([cx - side * a * 0.95, cy + 0.3 * b, rim_z]))
    s = np.linspace(0.0, 1.0, 7)[:, None]
    bridge = inner[0] + s * (inner[1] - inner[0]) + np.array([0.0, 3.0, 1.0]) * np.sin(np.pi * s)
    parts.append(_tube(bridge, GLASSES_TUBE_MM))
    return _merge(parts), _merge(lenses), {"in_front_of_eye_corners_mm": float(gap)}


def _temple(face: _Face, hinge: np.ndarray, side: float, ear_z: float) -> np.ndarray:
    """The path (k, 3) mm of one temple of the glasses: from the hinge straight back toward the
    ear, 3 mm clear of the side of the head (which it follows, over the ear too)."""
    nose_x = face.points["nose_tip"][0]
    band = face.skin[np.abs(face.skin[:, 1] - hinge[1]) < 6.0]
    path = [hinge]
    for z in np.arange(hinge[2] - 10.0, ear_z - 1e-6, -10.0):
        near = band[np.abs(band[:, 2] - z) < 5.0]
        width = np.abs(near[:, 0] - nose_x).max() + 3.0 if len(near) else 0.0
        path.append([nose_x + side * max(width, abs(hinge[0] - nose_x)), hinge[1], z])
    return np.array(path)


def _hand(shape, face: _Face, rng):
    """A hand (an ellipsoid 90 x 180 x 30 mm) in the model frame over a cheek, the mouth or the
    chin, its palm 20-60 mm in front of the skin there: (mesh, draws). Its length reaches away
    from the nose tip, but its width does not keep clear of it: over the mouth (the hand lying
    sideways) or turned, it often hides the nose tip from the camera. Kept so: a hand over the
    nose is a case a real frame can hold, and the benchmarks report it apart."""
    p = face.points
    target = str(rng.choice(["cheek", "mouth", "chin"]))
    side = "right" if rng.random() < 0.5 else "left"
    if target == "cheek":
        spot = (p[f"eye_outer_{side}"] + p[f"mouth_{side}"]) / 2
    elif target == "mouth":
        spot = (p["mouth_right"] + p["mouth_left"]) / 2
    else:
        spot = face.chin
    gap = rng.uniform(20.0, 60.0)
    a, b, c = HAND_SEMI_AXES_MM
    # Only partly over the face: the palm over the spot, the rest of the hand reaching away from
    # the nose tip (down from the chin, out from a cheek, sideways from the mouth).
    away = spot[:2] - p["nose_tip"][:2]
    if target == "mouth":
        away = np.array([1.0 if side == "left" else -1.0, -0.3])
    away = away / max(np.linalg.norm(away), 1e-9)
    angle = np.degrees(np.arctan2(away[1], away[0])) - 90.0 + rng.uniform(-25.0, 25.0)
    turn = rotation_matrix(rng.uniform(-15, 15), rng.uniform(-15, 15), angle)
    spot = np.array([*(spot[:2] + 0.45 * b * turn[:2, 1]), spot[2]])
    # The palm must not cut through the face: keep it in front of every skin point it covers
    # (its outline in the hand's own frame, the small tilts ignored).
    local = (shape[:, :2] - spot[:2]) @ turn[:2, :2]
    reach = (local[:, 0] / a) ** 2 + (local[:, 1] / b) ** 2 < 1.0
    skin_z = shape[reach, 2].max() if reach.any() else spot[2]
    centre = np.array([spot[0], spot[1], max(spot[2] + gap, skin_z + 5.0) + c])
    vertices, triangles = _superellipsoid((a, b, c), (2.0, 2.0))
    return ((vertices @ turn.T + centre, triangles),
            {"over": target if target != "cheek" else f"cheek_{side}", "gap_mm": float(gap),
             "angle_deg": float(angle)})


def _torso_and_neck(origin, body, neck_top, top_y, neck_z):
    """Camera-frame meshes [(vertices, triangles), ...] of a torso whose shoulders are at model
    height top_y (mm), centred under the neck's axis at model depth neck_z, and of a neck from the
    camera point neck_top (inside the head) down into it. origin (3,) and body (3, 3) map the body's
    model-like coordinates (y up, front toward +z, mm) to the camera."""
    semi = TORSO_SEMI_AXES_MM
    # Square-ish shoulders, an oval chest; fine rings where the shoulders round off.
    vertices, triangles = _superellipsoid(semi, (2.2, 5.0), resolution=(48, 64))
    centre = np.array([0.0, top_y - semi[1], neck_z - 10.0])
    torso = ((vertices + centre) @ body.T + origin, triangles)
    neck_bottom = np.array([0.0, top_y - 40.0, neck_z]) @ body.T + origin
    return [torso, _tube(np.stack([neck_top, neck_bottom]), NECK_RADIUS_MM, sides=24, caps=True)]


def _chair(origin, body, top_y, neck_z):
    """A chair back (a rounded box 450 x 500 x 70 mm) whose front touches the torso's back and
    whose top rises 150 mm above the shoulders; camera frame (vertices, triangles)."""
    a, b, c = CHAIR_SEMI_AXES_MM
    back = neck_z - 10.0 - TORSO_SEMI_AXES_MM[2]
    vertices, triangles = _superellipsoid((a, b, c), (6.0, 6.0))
    centre = np.array([0.0, top_y + 150.0 - b, back - c])
    return (vertices + centre) @ body.T + origin, triangles


# ---- non-face frames ----------------------------------------------------------------------------

def _point_at(intrinsics: Intrinsics, du: float, dv: float, z: float) -> np.ndarray:
    """The camera point (3,) mm at depth z seen du, dv pixels from the principal point."""
    return np.array([du * z / intrinsics.fx, dv * z / intrinsics.fy, z])


def _wall_scene(intrinsics, rng):
    tilt = (rng.uniform(-20.0, 20.0), rng.uniform(-30.0, 30.0))
    return [_plane(np.array([0.0, 0.0, rng.uniform(600.0, 1500.0)]), tilt)]


def _ball_scene(intrinsics, rng):
    centre = _point_at(intrinsics, rng.uniform(-60, 60), rng.uniform(-40, 40), rng.uniform(600.0, 1000.0))
    r = rng.uniform(80.0, 100.0)
    vertices, triangles = _superellipsoid((r, r, r), (2.0, 2.0))
    wall = _plane(centre + [0.0, 0.0, rng.uniform(300.0, 900.0)], (rng.uniform(-8, 8), rng.uniform(-15, 15)))
    return [(vertices + centre, triangles), wall]


def _headless_scene(intrinsics, rng):
    """A neck and torso where a person's would be (a typical head's anchors, no head)."""
    nose = _point_at(intrinsics, rng.uniform(-40, 40), rng.uniform(-30, 30), rng.uniform(700.0, 1000.0))
    body = rotation_matrix(0.0, rng.uniform(-25.0, 25.0), 0.0) @ MODEL_TO_CAMERA
    menton_y, neck_z = -100.0, 5.0  # model frame of a head whose nose tip is at (0, -15, 115)
    origin = nose - body @ np.array([0.0, -15.0, 115.0])
    top_y = menton_y - rng.uniform(110.0, 140.0)
    neck_top = body @ np.array([0.0, menton_y + 10.0, neck_z]) + origin  # a bare, capped stump
    wall = _plane(nose + [0.0, 0.0, rng.uniform(300.0, 900.0)], (rng.uniform(-8, 8), rng.uniform(-15, 15)))
    return _torso_and_neck(origin, body, neck_top, top_y, neck_z) + [wall]


def _room_scene(intrinsics, rng):
    """Floor, back wall, one side wall and a box or a table, seen from 0.7-1.3 m above the floor by
    a camera looking 0-20 deg down."""
    h = rng.uniform(700.0, 1300.0)     # the floor is at y = +h (y down)
    back = rng.uniform(2500.0, 3800.0)
    side = rng.choice([-1.0, 1.0]) * rng.uniform(900.0, 1800.0)
    big = 6000.0
    meshes = [_box((0.0, h + 5.0, big / 2), (big, 5.0, big / 2)),          # floor
              _box((0.0, h - big / 2, back + 5.0), (big, big / 2, 5.0)),  # back wall
              _box((side + np.sign(side) * 5.0, h - big / 2, back / 2), (5.0, big / 2, back / 2))]
    x, z = rng.uniform(-600.0, 600.0), rng.uniform(1200.0, 2200.0)
    if rng.random() < 0.5:
        half = rng.uniform(150.0, 300.0, size=3)
        meshes.append(_box((x, h - half[1], z), half))
    else:  # a table: a 30 mm top 720 mm above the floor on four legs
        top = h - 720.0
        meshes.append(_box((x, top, z), (400.0, 15.0, 250.0)))
        for dx in (-370.0, 370.0):
            for dz in (-220.0, 220.0):
                meshes.append(_box((x + dx, (top + h) / 2, z + dz), (20.0, (h - top) / 2, 20.0)))
    # Looking down by `pitch` turns the room up by it about the camera's x axis.
    turn = rotation_matrix(rng.uniform(0.0, 20.0), rng.uniform(-20.0, 20.0), 0.0)
    return [(vertices @ turn.T, triangles) for vertices, triangles in meshes]


# ---- primitive meshes: (vertices (m, 3) float64 mm, triangles (t, 3) int32) ---------------------

def _grid_triangles(rows: int, cols: int, wrap: bool) -> np.ndarray:
    """Two triangles per cell of a row-major rows x cols vertex grid; wrap joins the last column
    to the first (a closed ring)."""
    idx = np.arange(rows * cols).reshape(rows, cols)
    left = idx if wrap else idx[:, :-1]
    right = np.roll(idx, -1, axis=1) if wrap else idx[:, 1:]
    a, b, c, d = left[:-1], right[:-1], left[1:], right[1:]
    return np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                           np.stack([b, d, c], -1).reshape(-1, 3)]).astype(np.int32)


def _spow(w: np.ndarray, e: float) -> np.ndarray:
    return np.sign(w) * np.abs(w) ** e


def _superellipsoid(semi_axes, exponents, resolution=(24, 48)):
    """A superellipsoid centred at the origin, axis-aligned: ((|x/a|^p + |z/c|^p)^(q/p) + |y/b|^q = 1)
    with exponents (p, q); (2, 2) is an ellipsoid, large ones a rounded box. resolution: (rings,
    points per ring)."""
    a, b, c = semi_axes
    p, q = exponents
    lat = np.linspace(-np.pi / 2, np.pi / 2, resolution[0])
    lon = np.linspace(0.0, 2 * np.pi, resolution[1], endpoint=False)
    lat, lon = np.meshgrid(lat, lon, indexing="ij")
    ring = _spow(np.cos(lat), 2.0 / q)
    vertices = np.stack([a * ring * _spow(np.cos(lon), 2.0 / p), b * _spow(np.sin(lat), 2.0 / q),
                         c * ring * _spow(np.sin(lon), 2.0 / p)], axis=-1).reshape(-1, 3)
    return vertices, _grid_triangles(*resolution, wrap=True)


def _tube(path, radius: float, *, closed: bool = False, sides: int = 8, caps: bool = False):
    """A tube of the given radius (mm) along a polyline path (k, 3): a closed ring when closed,
    with flat end caps when caps (a two-point path with caps is a cylinder)."""
    path = np.asarray(path, dtype=np.float64)
    if closed:
        tangent = np.roll(path, -1, axis=0) - np.roll(path, 1, axis=0)
    else:
        tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    ref = np.where(np.abs(tangent[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    n1 = np.cross(tangent, ref)
    n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
    n2 = np.cross(tangent, n1)
    if closed:  # repeat the first ring at the end to close the loop
        path, n1, n2 = (np.concatenate([x, x[:1]]) for x in (path, n1, n2))
    angle = np.linspace(0.0, 2 * np.pi, sides, endpoint=False)
    rings = path[:, None] + radius * (np.cos(angle)[None, :, None] * n1[:, None]
                                      + np.sin(angle)[None, :, None] * n2[:, None])
    vertices = rings.reshape(-1, 3)
    triangles = _grid_triangles(len(path), sides, wrap=True)
    if caps:
        m = len(vertices)
        ring = np.arange(sides)
        start = np.stack([np.full(sides, m), np.roll(ring, -1), ring], axis=1)
        end_ring = ring + (len(path) - 1) * sides
        end = np.stack([np.full(sides, m + 1), end_ring, np.roll(end_ring, -1)], axis=1)
        vertices = np.concatenate([vertices, path[[0, -1]]])
        triangles = np.concatenate([triangles, start, end]).astype(np.int32)
    return vertices, triangles


def _disc(centre, a: float, b: float, n: int = 24):
    """A flat elliptic disc with semi-axes a (x) and b (y) mm facing +z, centred at centre."""
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    vertices = np.concatenate([[[0.0, 0.0, 0.0]], np.stack([a * np.cos(t), b * np.sin(t), 0 * t], 1)])
    ring = np.arange(1, n + 1)
    triangles = np.stack([np.zeros(n, int), ring, np.roll(ring, -1)], axis=1).astype(np.int32)
    return vertices + np.asarray(centre, dtype=np.float64), triangles


def _plane(point, tilt_deg, half_size: float = 6000.0):
    """A square plane (half_size mm) through the camera point (3,), facing the camera, turned by
    tilt_deg = (about x, about y) degrees."""
    turn = rotation_matrix(tilt_deg[0], tilt_deg[1], 0.0)
    corners = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], dtype=np.float64) * half_size
    return corners @ turn.T + np.asarray(point, dtype=np.float64), np.array([[0, 1, 2], [0, 2, 3]], np.int32)


def _box(centre, half_extents):
    """An axis-aligned box with the given centre and half extents (mm)."""
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    triangles = np.array([t for a, b, c, d in faces for t in ((a, b, c), (a, c, d))], np.int32)
    vertices = corners * np.asarray(half_extents, dtype=np.float64) + np.asarray(centre, dtype=np.float64)
    return vertices, triangles


def _posed(mesh, pose: Pose):
    """A model-frame mesh moved into the camera by pose."""
    return pose.apply(mesh[0]), mesh[1]


def _merge(meshes):
    """One mesh (vertices, triangles) of several."""
    offsets = np.cumsum([0] + [len(v) for v, _ in meshes[:-1]])
    return (np.concatenate([v for v, _ in meshes]),
            np.concatenate([t + o for (_, t), o in zip(meshes, offsets)]).astype(np.int32))
