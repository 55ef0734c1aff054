"""Finding the face on a real frame: clean, segment, nose-tip candidates, hypotheses verified by
aligning the model's mean face.

A real frame holds a head touching a torso, a chair or a wall, hair and clutter at its edges,
flying pixels along depth edges and faces turned by up to 60 degrees. No single heuristic (the
nearest point, the most prominent point) survives all of that, so:

1. flying pixels (few neighbours at their depth) are dropped;
2. the frame is cut into smooth segments at depth discontinuities; segments too small for a head
   at their distance are ignored;
3. in every segment, points that stand out from their surroundings (the nose's prominence,
   measured against the same segment only, so that a wall or a torso behind does not count) are
   nose-tip candidates; the `max_candidates` most prominent of the whole frame are verified;
4. each candidate is tried with several start rotations (yaw 0 and +-30 deg): the mean face's inner
   crop is placed with its nose tip there and aligned by Open3D's point-to-plane ICP with a Tukey
   kernel (two stages; the second leaves out scan points well in front of the face: hands,
   beards); the alignment is scored against the depth map by visibility: the share of the face's
   seen, unoccluded vertices within TIGHT_INLIER_MM of the scan, less the shares that lie in front
   of it in space the sensor saw to be empty (a face cannot be there), that land off the scan, and
   that are hidden beyond OCCLUDED_FREE_SHARE, plus PROMINENCE_WEIGHT for a nose-like candidate;
5. the distinct hypotheses that clear `min_inlier_share`, `max_free_space_share` and
   MAX_OCCLUDED_SHARE are the faces, best first (the fitter tries up to three and keeps the first
   that passes its own checks); none: the frame has no face.

The face region given to the fitter is then the scan around the hypothesis's nose tip, cut by
the model's own crop rule in the model's frame (so a turned face keeps its far cheek).
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .camera import backproject
from .depth import MIN_VALID_PIXELS, DepthMap
from .open3d_module import open3d
from .pose import MODEL_TO_CAMERA, Pose, rotation_matrix
from .threads import one_open3d_thread, verification_threads

MAX_FACE_DEPTH_MM = 3000.0   # a face further away has too few pixels to fit (and 7999 = saturated)
MIN_FACE_DEPTH_MM = 250.0
JUMP_MIN_MM = 15.0           # a depth step larger than this (or JUMP_PX pixel footprints) between
JUMP_PX = 8.0                # neighbours is a discontinuity: another surface, not the same one
FACE_RADIUS_MM = 90.0        # ter Haar and Veltkamp used 100 mm; inside the model crop (100 mm)
FACE_DEPTH_MM = 60.0         # and at most this far behind the nose tip, in the face's own frame
NOSE_CONTEXT_MM = 20.0       # Gaussian sigma of the surroundings the nose tip must stand out from
NOSE_SPACING_MM = 30.0       # candidates closer than this are one candidate
NEARNESS_WINDOW_MM = 60.0    # nearness is judged against the nearest point this close around
NOSE_NEARNESS = 0.5          # prominence traded per mm behind that nearest point
MIN_PROMINENCE_MM = 1.5
# The localiser's frontal pass scores candidates by prominence less this many times the depth
# noise around them (`_local_noise`), and that score is also what the MIN_PROMINENCE_MM cut and
# the verifier's prominence bonus see (the fit's nose checks and the profile pass use plain
# prominence): the true nose was among a frame's 10 candidates on 320 -> 321 of 324 real crops
# (the first on 53 -> 60, among the first three on 203 -> 225) and on 48 -> 53 of 60 frames of
# an outside evaluator's simulator turned less than 45 deg (two noise levels;
# docs/architecture.md, session 19).
NOISE_PENALTY = 3.0
TARGET_RADIUS_MM = 140.0    # scan kept around a candidate for its alignment
TARGET_POINTS = 4000        # and thinned to about this many points
FACE_POINTS = 400           # vertices of the mean face's inner crop that are aligned and scored
# 200 face points against 2000 scan points localised as many real frames at 3/4 of the time,
# but the fits that started there were worse: synthetic people in hard scenes were recognised
# 92.8 % right instead of 97.8 % (benchmarks/recognition.py), so the alignment keeps them all.
# (max correspondence distance mm, iterations, occluder margin mm or None): the coarse stage runs
# for every hypothesis, the fine one only for the REFINED best after it (most are far off).
ICP_STAGES = ((25.0, 15, None), (10.0, 10, 8.0))
REFINED = 10
OCCLUDED_FREE_SHARE = 0.3   # a hand or a beard may hide this much of a face before it counts against it
MAX_OCCLUDED_SHARE = 0.6    # more hidden than this is no verified face
# Ranking (measured on ../shared/data/kinect2-faces with the ICT mean face, 108 frames): the share
# of visible vertices within TIGHT_INLIER_MM ranks the right placement first on 74 % of frames,
# because a rigid mean face fits a round skull under hair about as well as a face; adding the
# candidate's prominence (a nose stands out 15-30 mm, a tuft of hair 5-10 mm) raises it to 85 %
# (94 % within 8 px), and the full fit of the winner refines the rest.
TIGHT_INLIER_MM = 3.0
PROMINENCE_WEIGHT = 0.2
PROMINENCE_FULL_MM = 25.0


@dataclass(frozen=True)
class LocaliseOptions:
    """How hard the localiser looks, and when it says "no face".

    max_candidates : nose-tip candidates verified, most prominent first
    yaw_starts_deg : start rotations tried for each candidate
    profile_yaws_deg, profile_candidates : for faces turned further, this many candidates most
        prominent along each of these turned axes, each tried with its own rotation
    inlier_mm : a visible model vertex within this of the scan's depth is an inlier
    free_space_mm : one more than this in front of the scan lies in space the sensor saw empty
        (real faces differ from the mean face by up to ~10 mm, an open mouth by more)
    min_inlier_share, max_free_space_share : the best hypothesis must clear both to be a face
    """

    max_candidates: int = 10
    # Starts at +-60 deg decided no ok fit of 324 real crops or 100 hard simulated frames (the
    # fits were the same to the bit without them; faces turned that far are the profile pass's)
    # and cost 12 % of a real crop's fit_s (session 10).
    yaw_starts_deg: tuple = (0.0, -30.0, 30.0)
    profile_yaws_deg: tuple = (-50.0, 50.0)
    # 8, not 4 (session 10): on 21 hard frames turned 45-60 deg the nose was the 5th-9th most
    # prominent point along the turned axis on 6; 5 of them fitted instead of 3 (median 2.6 ->
    # 1.4 mm, none above 3 mm), real crops the same to the bit, 4-7 % more mean fit_s over hard
    # frames (the pass runs whenever the frontal one finds no face).
    profile_candidates: int = 8
    inlier_mm: float = 6.0
    free_space_mm: float = 15.0
    min_inlier_share: float = 0.5
    max_free_space_share: float = 0.15
    face_radius_mm: float = FACE_RADIUS_MM
    face_depth_mm: float = FACE_DEPTH_MM


@dataclass(frozen=True)
class Hypothesis:
    """One verified guess: where the nose is and how the mean face sits there.

    nose_px : the candidate's pixel (u, v) in the original scan (an ROI's offset added)
    start_yaw_deg : the start rotation the alignment began from
    pose : the mean face's pose after the quick alignment (scale 1)
    inlier_share : share of the face's seen, unoccluded vertices on the scan (within inlier_mm)
    free_space_share : share of its camera-facing vertices in front of the scan (free_space_mm)
    occluded_share : share of the visible vertices behind something nearer (hand, beard, hair)
    score : what ranks hypotheses (see `_Verifier.hypothesis`)
    """

    nose_px: tuple
    start_yaw_deg: float
    pose: Pose
    inlier_share: float
    free_space_share: float
    score: float
    occluded_share: float = 0.0

    def to_dict(self) -> dict:
        return {"nose_px": [float(x) for x in self.nose_px], "start_yaw_deg": self.start_yaw_deg,
                "pose": self.pose.to_dict(), "inlier_share": self.inlier_share,
                "free_space_share": self.free_space_share, "occluded_share": self.occluded_share,
                "score": self.score}


@dataclass(frozen=True)
class Localisation:
    """What `localise` found.

    hypotheses : every verified guess, best score first
    faces : the distinct hypotheses that pass the face test (at most `max_faces`, nose tips
        NOSE_SPACING_MM apart), best first, each with its face region: (Hypothesis, DepthMap)
    reasons : why there is no face (empty when `faces` is not)
    """

    hypotheses: tuple
    faces: tuple
    reasons: tuple
    candidates: int
    segments: int

    @property
    def found(self) -> bool:
        return bool(self.faces)

    @property
    def best(self) -> Hypothesis | None:
        if self.faces:
            return self.faces[0][0]
        return self.hypotheses[0] if self.hypotheses else None

    @property
    def face(self) -> DepthMap | None:
        return self.faces[0][1] if self.faces else None

    def to_dict(self) -> dict:
        return {"found": self.found, "reasons": list(self.reasons), "candidates": self.candidates,
                "segments": self.segments, "face_hypotheses": len(self.faces),
                "best": self.best.to_dict() if self.best else None,
                "face_region_px": (None if self.face is None else
                                   [*self.face.offset, self.face.shape[1], self.face.shape[0]])}


def jump_mm(depth_mm: np.ndarray, fx: float) -> np.ndarray:
    """The depth step between neighbouring pixels above which they lie on different surfaces."""
    return np.maximum(JUMP_MIN_MM, JUMP_PX * depth_mm / fx)


def clean(depth: DepthMap) -> DepthMap:
    """Drop depth no face can have and flying pixels: a pixel with fewer than three of its eight
    neighbours at its own depth hangs between surfaces (mixed pixels at depth edges)."""
    d = np.where((depth.depth_mm >= MIN_FACE_DEPTH_MM) & (depth.depth_mm <= MAX_FACE_DEPTH_MM),
                 depth.depth_mm, 0.0)
    valid = d > 0
    limit = jump_mm(d, depth.intrinsics.fx)
    padded = np.pad(d, 1)
    h, w = d.shape
    agree = np.zeros(d.shape, np.int8)
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            if du == 0 and dv == 0:
                continue
            other = padded[1 + dv:1 + dv + h, 1 + du:1 + du + w]
            agree += (other > 0) & (np.abs(other - d) <= limit)
    return depth.with_depth(np.where(valid & (agree >= 3), d, 0.0))


def segments(depth: DepthMap) -> tuple[np.ndarray, int]:
    """Label smooth surfaces: 4-connected pixels whose depth steps stay below `jump_mm`.
    Returns (labels (H, W) int, count); 0 = no depth or a discontinuity."""
    from scipy.ndimage import label

    d = depth.depth_mm
    valid = d > 0
    limit = jump_mm(d, depth.intrinsics.fx)
    smooth = valid.copy()
    # A step between two pixels with depth; a hole beside a pixel is no step (Kinect v1 shadows
    # would otherwise fray every surface).
    step_u = (np.abs(np.diff(d, axis=1)) > limit[:, 1:]) & valid[:, 1:] & valid[:, :-1]
    step_v = (np.abs(np.diff(d, axis=0)) > limit[1:]) & valid[1:] & valid[:-1]
    # A pixel next to a step belongs to neither side: cutting there separates the surfaces.
    smooth[:, 1:] &= ~step_u
    smooth[:, :-1] &= ~step_u
    smooth[1:] &= ~step_v
    smooth[:-1] &= ~step_v
    return label(smooth)


def nose_candidates(depth: DepthMap, labels: np.ndarray, max_candidates: int,
                    axis=None, frame_edges: bool = True, mapper=map,
                    noise_penalty: float = 0.0) -> list[tuple[float, int, int]]:
    """(prominence mm, u, v) of the most prominent points of every head-sized segment, best
    first (with a noise_penalty, the prominence less it). Prominence: the segment's mean depth
    around the point (Gaussian, NOSE_CONTEXT_MM) minus the point's depth, less NOSE_NEARNESS
    per mm behind the nearest point close around
    (hair on a forehead tilted forward, a chin on a bowed head stand out too, but lie further
    back than the nose or are wider).

    axis : measure depth along this unit camera-frame axis instead of the optical axis (see
        `_depth_along`): a face turned by 45-60 degrees has its near cheek nearer the camera
        than its nose, and its nose stands out only along its own axis.
    frame_edges : no candidates within a sigma of the image's edges (beyond a frame's or a
        user's crop's edge the scan is unknown; a face region's edges are our own cut).
    mapper : how the segments are mapped (a thread pool's map: SciPy's filters and numpy release
        the GIL); the candidates are the same whatever it is.
    noise_penalty : less this many times the depth noise around the point (`_local_noise`): a
        far, noisy wall's single pixels stand out by 30-36 mm (sigma 6-7 mm at 2 m on Kinect v1),
        more than a nose (see NOISE_PENALTY)."""
    from scipy.ndimage import find_objects

    boxes = [(index, box) for index, box in enumerate(find_objects(labels), start=1) if box is not None]
    # The largest first, so that a pool starts on a whole frame's wall before the person.
    boxes.sort(key=lambda ib: -(ib[1][0].stop - ib[1][0].start) * (ib[1][1].stop - ib[1][1].start))
    found = [c for cs in mapper(lambda ib: _segment_candidates(depth, labels, *ib, axis, frame_edges,
                                                               noise_penalty), boxes)
             for c in cs]
    found.sort(reverse=True)
    return found[:max_candidates]


def _segment_candidates(depth: DepthMap, labels: np.ndarray, index: int, box, axis,
                        frame_edges: bool, noise_penalty: float = 0.0) -> list[tuple[float, int, int]]:
    """`nose_candidates` of one segment (its label and bounding box), unsorted."""
    from scipy.ndimage import maximum_filter

    fx = depth.intrinsics.fx
    mask = labels[box] == index
    d = np.where(mask, depth.depth_mm[box], 0.0)
    z = float(np.median(d[mask]))
    if axis is not None:
        d = np.where(mask, _depth_along(depth, box, axis), 0.0)
    px_per_mm = fx / z
    # A face is at least ~80 x 80 mm of one surface (less would be a hand, a lamp, a mug).
    rows, cols = np.nonzero(mask)
    if (np.ptp(cols) + 1) / px_per_mm < 80.0 or (np.ptp(rows) + 1) / px_per_mm < 80.0:
        return []
    if mask.sum() < 0.3 * (80.0 * px_per_mm) ** 2:
        return []
    sigma = NOSE_CONTEXT_MM * px_per_mm
    window = max(3, int(round(2 * NEARNESS_WINDOW_MM * px_per_mm)) | 1)
    surroundings, support, nearest = _surroundings(d, mask, sigma, window)
    score = surroundings - d - NOSE_NEARNESS * np.where(mask, d - nearest, 0.0)
    if noise_penalty:
        score -= noise_penalty * _local_noise(d, mask, sigma)
    # Points with most of their surroundings missing lie on the rim (a profile's nose does
    # too, but the start rotations of other candidates reach it); nor is the frame's edge a
    # nose: what lies beyond it is unknown, not background.
    score[~mask | (support < 0.4)] = -np.inf
    edge = int(np.ceil(sigma)) if frame_edges else 0
    rows0, cols0 = box[0].start, box[1].start
    h, w = depth.shape
    score[:max(edge - rows0, 0)] = -np.inf
    score[:, :max(edge - cols0, 0)] = -np.inf
    score[max(h - edge - rows0, 0):] = -np.inf
    score[:, max(w - edge - cols0, 0):] = -np.inf
    spacing = max(3, int(round(2 * NOSE_SPACING_MM * px_per_mm)) | 1)
    peaks = (score == maximum_filter(score, size=spacing)) & (score > MIN_PROMINENCE_MM)
    return [(float(score[v, u]), int(u + cols0), int(v + rows0)) for v, u in zip(*np.nonzero(peaks))]


def _local_noise(d: np.ndarray, mask: np.ndarray, sigma_px: float) -> np.ndarray:
    """Per-pixel depth noise (mm) of a segment around each pixel: the Gaussian-weighted RMS of
    each pixel's difference from the mean of its four neighbours (iid noise sigma gives
    1.118 sigma), over the pixels whose four neighbours lie on the segment."""
    inner = mask.copy()
    inner[1:] &= mask[:-1]
    inner[:-1] &= mask[1:]
    inner[:, 1:] &= mask[:, :-1]
    inner[:, :-1] &= mask[:, 1:]
    p = np.pad(d, 1, mode="edge")
    r = d - 0.25 * (p[:-2, 1:-1] + p[2:, 1:-1] + p[1:-1, :-2] + p[1:-1, 2:])
    r2 = np.where(inner, r * r, 0.0)
    mean_r2 = _surroundings(r2, inner, sigma_px, 3)[0] if inner.any() else np.zeros_like(d)
    return np.sqrt(np.maximum(mean_r2, 0.0)) / 1.118


def _depth_along(depth: DepthMap, box, axis) -> np.ndarray:
    """Each pixel's distance (mm) along a unit axis in the camera frame: along the axis a turned
    face looks down (the camera's depth axis turned with it, `Pose.rotation[:, 2]`), its nose
    is the nearest point, as a frontal face's is in depth."""
    k = depth.intrinsics
    rows, cols = np.mgrid[box[0], box[1]]
    z = depth.depth_mm[box]
    return axis[0] * (cols - k.cx) * z / k.fx + axis[1] * (rows - k.cy) * z / k.fy + axis[2] * z


COARSE_SIGMA_PX = 3.0  # surroundings are smoothed on cells of sigma / this many pixels (at least 1)


def _surroundings(d: np.ndarray, mask: np.ndarray, sigma_px: float,
                  window_px: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For every pixel of one segment: the segment's Gaussian-weighted mean depth around it
    (sigma_px; outside the frame counts as missing), the weight of the segment in that mean
    (support, 0..1) and the nearest depth within window_px.

    A face at 1 m on a 640x480 frame has sigma ~10 px: the means are taken on cells of about
    sigma / COARSE_SIGMA_PX pixels (block sums, then the Gaussian there) and interpolated back,
    which costs a ninth of the full-resolution filters. Measured on 20 hard simulated frames and
    17 real crops: the same candidates, prominence 0.02 mm apart in the median (0.3 mm at the
    95th percentile)."""
    from scipy.ndimage import gaussian_filter, minimum_filter

    f = max(1, int(sigma_px // COARSE_SIGMA_PX))
    far = np.where(mask, d, np.inf)
    if f == 1:
        support = gaussian_filter(mask.astype(float), sigma_px, mode="constant")
        total = gaussian_filter(d, sigma_px, mode="constant")
        return (total / np.maximum(support, 1e-9), support,
                minimum_filter(far, size=window_px))
    h, w = d.shape
    rows, cols = -(-h // f), -(-w // f)
    pad = ((0, rows * f - h), (0, cols * f - w))

    def cells(image, reduce, fill):  # one axis at a time: much faster than axis=(1, 3)
        blocks = np.pad(image, pad, constant_values=fill).reshape(rows, f, cols, f)
        return reduce(reduce(blocks, axis=3), axis=1)

    weight = gaussian_filter(cells(mask.astype(float), np.sum, 0.0), sigma_px / f, mode="constant")
    total = gaussian_filter(cells(d, np.sum, 0.0), sigma_px / f, mode="constant")
    nearest = minimum_filter(cells(far, np.min, np.inf), size=max(3, -(-window_px // f) | 1))
    # Cell i's centre is pixel f * i + (f - 1) / 2: interpolate linearly between centres.
    def axis(n, cells_n):
        x = np.clip((np.arange(n) - (f - 1) / 2) / f, 0, cells_n - 1)
        i0 = np.minimum(x.astype(int), cells_n - 1)
        i1 = np.minimum(i0 + 1, cells_n - 1)
        return i0, i1, x - i0

    r0, r1, a = axis(h, rows)
    c0, c1, b = axis(w, cols)

    def upsample(coarse):
        by_row = coarse[r0] * (1 - a)[:, None] + coarse[r1] * a[:, None]
        return by_row[:, c0] * (1 - b) + by_row[:, c1] * b

    total, weight = upsample(total), upsample(weight)
    nearest = np.repeat(np.repeat(nearest, f, axis=0), f, axis=1)[:h, :w]
    return total / np.maximum(weight, 1e-9), weight / (f * f), nearest


def face_nose_candidates(face: DepthMap, axis=None) -> list[tuple[float, int, int]]:
    """The face region's nose-tip candidates that `nose_near` chooses from (prominence along
    `axis`): a fit asks twice, for its nose cue and for its nose check, so it can keep them."""
    labels, _ = segments(face)
    # Without the frame-edge rule: a turned face's nose lies on its region's edge.
    return nose_candidates(face, labels, 5, axis, frame_edges=False)


def nose_near(face: DepthMap, point_mm: np.ndarray, radius_mm: float = 15.0,
              axis=None, candidates=None) -> tuple[float, tuple[int, int]] | None:
    """The most prominent nose-tip candidate of the face region within radius_mm of a
    camera-frame point (prominence along `axis`, see `nose_candidates`; or among `candidates`,
    `face_nose_candidates` of this face and axis): (prominence mm, (u, v) in original-scan
    pixels), or None."""
    best = None
    for prominence, u, v in face_nose_candidates(face, axis) if candidates is None else candidates:
        q = backproject(face.intrinsics, np.array([u]), np.array([v]),
                        np.array([face.depth_mm[v, u]]))[0]
        if np.linalg.norm(q - point_mm) <= radius_mm and (best is None or prominence > best[0]):
            best = (prominence, (u + face.offset[0], v + face.offset[1]))
    return best


def nose_prominence(face: DepthMap, point_mm: np.ndarray, radius_mm: float = 15.0,
                    axis=None, candidates=None) -> float:
    """The prominence (mm, along `axis`) of the face region's nose nearest a camera-frame point
    (0 if none within radius_mm): is there a nose where a fit put one? (`candidates`: see
    `nose_near`.)"""
    near = nose_near(face, point_mm, radius_mm, axis, candidates)
    return 0.0 if near is None else near[0]


@lru_cache(maxsize=4)
def _aligned_face(model) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mean face's inner-crop vertices that quick alignments use (about FACE_POINTS), their
    unit normals, and the nose anchor, in the camera's axes but unposed: once per model (the
    normals of a whole mean face cost 4 ms, a localisation 0.2 s). Shared by the verification
    threads, which only read them (writable all the same: Open3D's Vector3dVector refuses
    read-only arrays)."""
    from .mesh import vertex_normals

    inner = np.flatnonzero(model.regions["inner_face"])
    stride = max(1, len(inner) // FACE_POINTS)
    normals = vertex_normals(model.mean, model.triangles)
    return (model.mean[inner[::stride]] @ MODEL_TO_CAMERA.T, normals[inner[::stride]] @ MODEL_TO_CAMERA.T,
            model.mean[model.nose_anchor] @ MODEL_TO_CAMERA.T)


class _Verifier:
    """Aligns the mean face's inner crop at a candidate and scores it against the depth map
    (facing_only: align only the vertices that face the camera in the current pose)."""

    def __init__(self, depth: DepthMap, model, options: LocaliseOptions, facing_only: bool = False):
        self.depth = depth
        self.options = options
        self.facing_only = facing_only
        self.vertices, self.vertex_normals, self.tip = _aligned_face(model)
        self._targets = {}

    def _target(self, u: int, v: int):
        """The scan around pixel (u, v): points and grid normals within TARGET_RADIUS_MM, thinned
        to ~TARGET_POINTS, built once per candidate for every yaw; None when too few."""
        from .fitting.surface import ScanSurface

        if (u, v) in self._targets:
            return self._targets[(u, v)]
        k = self.depth.intrinsics
        z = self.depth.depth_mm[v, u]
        tip = backproject(k, np.array([u]), np.array([v]), np.array([z]))[0]
        # Only the window that can hold points within the radius: the surface's smoothing and
        # normals cost per pixel, and a 640x480 frame is mostly not this face.
        r = int(np.ceil(TARGET_RADIUS_MM * k.fx / max(z - TARGET_RADIUS_MM, 100.0)))
        h, w = self.depth.shape
        x0, y0 = max(u - r, 0), max(v - r, 0)
        window = self.depth.crop(x0, y0, min(u + r + 1, w) - x0, min(v + r + 1, h) - y0)
        points, normals = ScanSurface(window).point_cloud()
        near = np.sum((points - tip) ** 2, axis=1) < TARGET_RADIUS_MM ** 2
        target = None
        if near.sum() >= MIN_VALID_PIXELS:
            stride = max(1, int(np.ceil(near.sum() / TARGET_POINTS)))
            target = (points[near][::stride], normals[near][::stride])
        self._targets[(u, v)] = (tip, target)
        return tip, target

    def _in_front(self, points: np.ndarray, transform: np.ndarray, margin_mm: float) -> np.ndarray:
        """Which scan points lie more than margin_mm in front of the posed mean face (along the
        nearest vertex's outward normal, within 40 mm of the face)."""
        from scipy.spatial import cKDTree

        x = self.vertices @ transform[:3, :3].T + transform[:3, 3]
        n = self.vertex_normals @ transform[:3, :3].T
        dist, nearest = cKDTree(x).query(points)
        height = np.sum((points - x[nearest]) * n[nearest], axis=1)
        return (height > margin_mm) & (dist < 40.0)

    def hypothesis(self, u: int, v: int, yaw_deg: float, prominence_mm: float,
                   stages: tuple = ICP_STAGES, start: Pose | None = None) -> Hypothesis | None:
        """Align the mean face with its nose tip at pixel (u, v), turned by yaw_deg (or from
        `start`, a hypothesis's pose to refine by later stages), and score it: the share of
        visible vertices within TIGHT_INLIER_MM of the scan, less the shares in free space and
        off the scan (a real face's visible vertices all land on depth), plus PROMINENCE_WEIGHT
        for a candidate that stands out like a nose."""
        o3d = open3d()

        tip, target = self._target(u, v)
        if target is None:
            return None
        points, normals = target
        transform = np.eye(4)
        if start is None:
            rotation = rotation_matrix(0.0, yaw_deg, 0.0)
            transform[:3, :3] = rotation
            transform[:3, 3] = tip - rotation @ self.tip
        else:
            transform[:3, :3] = start.rotation
            transform[:3, 3] = start.translation_mm
        registration = o3d.pipelines.registration
        for distance, iterations, occluder_mm in stages:
            # A hand, a beard or a fringe in front of the face pulls a symmetric ICP off it:
            # scan points that far in front of the posed face are left out of the fine stage.
            keep = np.ones(len(points), bool)
            if occluder_mm is not None:
                keep = ~self._in_front(points, transform, occluder_mm)
            if keep.sum() < MIN_VALID_PIXELS:
                break
            source = self.vertices
            if self.facing_only:  # a turned face's far side has no partner on the scan
                facing = np.sum((self.vertex_normals @ transform[:3, :3].T)
                                * (source @ transform[:3, :3].T + transform[:3, 3]), axis=1) < 0
                if facing.sum() < 30:
                    break
                source = source[facing]
            source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source))
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[keep]))
            cloud.normals = o3d.utility.Vector3dVector(normals[keep])
            with one_open3d_thread():  # repeatable to the bit: see threads.py
                result = registration.registration_icp(
                    source, cloud, distance, transform,
                    registration.TransformationEstimationPointToPlane(registration.TukeyLoss(k=distance / 2)),
                    registration.ICPConvergenceCriteria(1e-3, 1e-3, iterations))
            transform = np.asarray(result.transformation)
        # An ICP that ran off (seen on a turned face's few camera-facing points: translations
        # of 1e14 mm) left the scan it was aligned to: no hypothesis.
        if not (np.all(np.isfinite(transform))
                and np.linalg.norm(transform[:3, :3] @ self.tip + transform[:3, 3] - tip) <= TARGET_RADIUS_MM):
            return None
        shares = self.visibility(transform[:3, :3], transform[:3, 3])
        # Occluders (a hand, a beard) hide part of a face but must not hide most of it: a face
        # placed behind a wall or a torso is "occluded" everywhere.
        score = (shares["tight"] - shares["free"] - shares["unseen"]
                 - max(shares["occluded"] - OCCLUDED_FREE_SHARE, 0.0)
                 + PROMINENCE_WEIGHT * min(prominence_mm, PROMINENCE_FULL_MM) / PROMINENCE_FULL_MM)
        pose = Pose.from_rotation(transform[:3, :3], transform[:3, 3], 1.0)
        ox, oy = self.depth.offset
        return Hypothesis((float(u + ox), float(v + oy)), float(yaw_deg), pose, shares["inlier"],
                          shares["free"], float(score), shares["occluded"])

    def visibility(self, rotation: np.ndarray, translation: np.ndarray) -> dict:
        """Shares of the posed face's camera-facing vertices: off the scan (outside the frame or
        on a hole: "unseen") and behind something nearer by more than inlier_mm (a hand, a
        beard, hair: "occluded") and in front of the scan by more than free_space_mm (in space the
        sensor saw empty: "free"), all of the facing vertices; and of the seen, unoccluded ones,
        those within inlier_mm and TIGHT_INLIER_MM of the scan."""
        x = self.vertices @ rotation.T + translation
        n = self.vertex_normals @ rotation.T
        facing = np.sum(n * x, axis=1) < 0
        n_facing = int(facing.sum())
        if n_facing == 0:
            return {"inlier": 0.0, "tight": 0.0, "free": 1.0, "unseen": 1.0, "occluded": 0.0}
        k = self.depth.intrinsics
        h, w = self.depth.shape
        z = np.maximum(x[:, 2], 1e-6)
        u = np.round(k.fx * x[:, 0] / z + k.cx).astype(int)
        v = np.round(k.fy * x[:, 1] / z + k.cy).astype(int)
        inside = facing & (x[:, 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        scan = np.zeros(len(x))
        scan[inside] = self.depth.depth_mm[v[inside], u[inside]]
        seen = inside & (scan > 0)
        gap = x[:, 2] - scan                     # > 0: the scan is nearer than the face
        occluded = seen & (gap > self.options.inlier_mm)
        judged = seen & ~occluded
        n_judged = max(int(judged.sum()), 1)
        return {"inlier": float((judged & (np.abs(gap) <= self.options.inlier_mm)).sum() / n_judged),
                "tight": float((judged & (np.abs(gap) <= TIGHT_INLIER_MM)).sum() / n_judged),
                "free": float((judged & (gap < -self.options.free_space_mm)).sum() / n_facing),
                "unseen": float((facing & ~seen).sum() / n_facing),
                "occluded": float(occluded.sum() / n_facing)}


def localise(depth: DepthMap, model, options: LocaliseOptions = LocaliseOptions(),
             max_faces: int = 3, profiles: bool = False) -> Localisation:
    """Find faces of `model`'s kind on a depth map (a whole frame, a crop, a band).

    Returns a Localisation; `.found` says whether a face was verified, `.reasons` why not,
    `.faces` the verified hypotheses with their face regions (cropped DepthMaps in the same
    camera), best first: a fitter tries them in turn and keeps the first that fits plausibly.
    profiles : look for faces turned 45-60 degrees instead: candidates prominent along the
        turned axes of `options.profile_yaws_deg`, each started at its own rotation. A second
        pass for when no face of the first fits: on real frames (yaw to 35 deg) those
        candidates outscored the frontal ones on a few frames and then fitted a face 80 mm off.
    """
    cleaned = clean(depth)
    labels, n_segments = segments(cleaned)
    # Candidates are found (per segment, or per turned axis) and their alignments verified on as
    # many Python threads as there are cores (Open3D's registration and SciPy's filters release
    # the GIL). Each ICP still runs on one Open3D thread (held here once for all of them) and
    # `map` keeps the order, so the result is the same to the bit whatever the number of threads.
    # The profile pass maps its two axes, each of which maps its segments in turn (not on the
    # pool: a task waiting on tasks of its own pool could wait for ever).
    with one_open3d_thread(), ThreadPoolExecutor(verification_threads()) as pool:
        # (prominence, u, v, start yaw): the most prominent points in depth with every start
        # rotation or, for faces turned further, those most prominent along a turned axis with
        # that rotation alone.
        if profiles:
            def along(yaw):
                # No noise penalty here: on an outside evaluator's simulator it fitted 3
                # more of 30 faces turned 45-60 deg, and lost a real crop (person06/51; session 19).
                return nose_candidates(cleaned, labels, options.profile_candidates,
                                       rotation_matrix(0.0, yaw, 0.0)[:, 2])

            starts = [(*c, yaw) for yaw, candidates in zip(options.profile_yaws_deg,
                                                           pool.map(along, options.profile_yaws_deg))
                      for c in candidates]
        else:
            starts = [(*c, yaw) for c in nose_candidates(cleaned, labels, options.max_candidates,
                                                         mapper=pool.map, noise_penalty=NOISE_PENALTY)
                      for yaw in options.yaw_starts_deg]
        if not starts:
            return Localisation((), (), ("no surface of a head's size stands out like a nose",),
                                0, n_segments)
        verifier = _Verifier(cleaned, model, options, facing_only=profiles)
        # Each candidate's scan target once (a candidate has several starts), then every start.
        list(pool.map(lambda uv: verifier._target(*uv), dict.fromkeys(s[1:3] for s in starts)))

        def coarse_of(start):
            prominence, u, v, yaw = start
            return verifier.hypothesis(u, v, yaw, prominence, stages=ICP_STAGES[:1]), prominence, u, v

        def refined_of(c):
            h, prominence, u, v = c
            return verifier.hypothesis(u, v, h.start_yaw_deg, prominence, stages=ICP_STAGES[1:],
                                       start=h.pose) or h

        coarse = [c for c in pool.map(coarse_of, starts) if c[0] is not None]
        coarse.sort(key=lambda c: c[0].score, reverse=True)
        # Only the best coarse alignments are refined (the rest keep their coarse pose and
        # score, ranked after them): the fine stage on every one cost a third of the localisation.
        refined = sorted(pool.map(refined_of, coarse[:REFINED]), key=lambda h: h.score, reverse=True)
    hypotheses = refined + [c[0] for c in coarse[REFINED:]]
    faces, tips = [], []
    for h in hypotheses:
        if len(faces) >= max_faces:
            break
        tip = h.pose.apply(model.mean[[model.nose_anchor]])[0]
        if _doubts(h, options) or any(np.linalg.norm(tip - t) < NOSE_SPACING_MM for t in tips):
            continue
        region = face_region(cleaned, model, h.pose, options)
        if region is not None:
            faces.append((h, region))
            tips.append(tip)
    reasons = ()
    if not faces:
        reasons = (("no candidate had enough depth around it for a face",) if not hypotheses
                   else _doubts(hypotheses[0], options) or ("too few pixels around the nose tip for a face",))
    return Localisation(tuple(hypotheses), tuple(faces), reasons,
                        len({(u, v) for _, u, v, _ in starts}), n_segments)


def _doubts(h: Hypothesis, options: LocaliseOptions) -> tuple:
    """Why a hypothesis is no face (empty: it is one)."""
    reasons = []
    if h.inlier_share < options.min_inlier_share:
        reasons.append(f"the best alignment of the mean face puts only {100 * h.inlier_share:.0f} % "
                       f"of it on the scan (a face: >= {100 * options.min_inlier_share:.0f} %)")
    if h.occluded_share > MAX_OCCLUDED_SHARE:
        reasons.append(f"{100 * h.occluded_share:.0f} % of the aligned mean face lies behind "
                       "nearer surfaces")
    if h.free_space_share > options.max_free_space_share:
        reasons.append(f"{100 * h.free_space_share:.0f} % of the aligned mean face lies in front "
                       f"of the scan, where the sensor saw nothing (a face: <= "
                       f"{100 * options.max_free_space_share:.0f} %)")
    return tuple(reasons)


def face_region(depth: DepthMap, model, pose: Pose, options: LocaliseOptions = LocaliseOptions(),
                margin_px: int = 4) -> DepthMap | None:
    """The scan pixels within face_radius_mm of the posed nose tip and at most face_depth_mm
    behind it along the face's own axis (the model crop's rule, so both cover the same face),
    cropped to their bounding box. None if fewer than MIN_VALID_PIXELS remain."""
    k = depth.intrinsics
    tip_cam = pose.apply(model.mean[[model.nose_anchor]])[0]
    u0, v0 = k.fx * tip_cam[0] / tip_cam[2] + k.cx, k.fy * tip_cam[1] / tip_cam[2] + k.cy
    r = options.face_radius_mm * k.fx / max(tip_cam[2] - options.face_radius_mm, 100.0)
    h, w = depth.shape
    window = np.zeros(depth.shape, bool)
    window[max(int(v0 - r), 0):max(int(v0 + r + 2), 0), max(int(u0 - r), 0):max(int(u0 + r + 2), 0)] = True
    vv, uu = np.nonzero(depth.valid & window)
    points = backproject(k, uu, vv, depth.depth_mm[vv, uu])
    # Back into the (unscaled) model frame: q = (R B)^T (p - t).
    q = (points - np.asarray(pose.translation_mm)) @ (pose.rotation @ MODEL_TO_CAMERA)
    tip = model.mean[model.nose_anchor]
    inside = ((np.linalg.norm(q - tip, axis=1) <= options.face_radius_mm)
              & (tip[2] - q[:, 2] <= options.face_depth_mm))
    if inside.sum() < MIN_VALID_PIXELS:
        return None
    mask = np.zeros(depth.shape, bool)
    mask[vv[inside], uu[inside]] = True
    rows, cols = vv[inside], uu[inside]
    x0, x1 = max(cols.min() - margin_px, 0), min(cols.max() + margin_px + 1, w)
    y0, y1 = max(rows.min() - margin_px, 0), min(rows.max() + margin_px + 1, h)
    return depth.with_depth(np.where(mask, depth.depth_mm, 0.0)).crop(x0, y0, x1 - x0, y1 - y0)
