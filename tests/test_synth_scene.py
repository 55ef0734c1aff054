"""The hard-scene simulator: torso, backdrops, flying pixels, fringe, beard, glasses, hand, Kinect
v2, wide poses and frames without a face. Frontal poses and a clean sensor where a test compares
geometry; the full sensor where it checks what the sensor does."""
import json
from dataclasses import asdict, replace

import numpy as np
import pytest

from pointface.camera import KINECT_V1, KINECT_V2, backproject, project
from pointface.pose import Pose
from pointface.synth import (BACKDROPS, NON_FACE_KINDS, Scene, SensorModel, quantise_disparity,
                             random_pose, random_scene, synthesize, synthesize_non_face)

CLEAN = SensorModel(noise=False, quantise=False, holes=False, background=True)
NOSE_MM = 750.0


def frontal(model, yaw_deg=0.0, nose_mm=NOSE_MM):
    """The mean face turned by yaw_deg with its nose tip on the optical axis at nose_mm."""
    base = Pose((0.0, yaw_deg, 0.0))
    t = np.array([0.0, 0.0, nose_mm]) - base.apply(model.mean[model.nose_tip][None])[0]
    return Pose((0.0, yaw_deg, 0.0), tuple(t))


def scan(model, scene=None, *, seed=0, sensor=CLEAN, yaw_deg=0.0, intrinsics=KINECT_V1):
    return synthesize(model, rng=np.random.default_rng(seed), coefficients=np.zeros(0),
                      pose=frontal(model, yaw_deg), intrinsics=intrinsics, sensor=sensor, scene=scene)


def px(truth, name):
    return np.round(truth["landmarks_px"][name]).astype(int)  # (u, v)


# ---- backwards compatibility ----------------------------------------------------------------

def test_scene_none_is_the_original_simulator(procedural_model):
    a, truth = synthesize(procedural_model, rng=np.random.default_rng(5))
    b, _ = synthesize(procedural_model, rng=np.random.default_rng(5), scene=None)
    np.testing.assert_array_equal(a, b)
    assert "scene" not in truth
    # The draws keep the original order: coefficients, then pitch, yaw, roll of the pose.
    rng = np.random.default_rng(5)
    rng.standard_normal(procedural_model.n_components)
    expected = [rng.uniform(-12, 12), rng.uniform(-20, 20), rng.uniform(-8, 8)]
    np.testing.assert_allclose(truth["pose"]["rotation_deg"], expected)


def test_pose_ranges_default_and_wide(procedural_model):
    shape = procedural_model.mean
    rng = np.random.default_rng(0)
    narrow = [random_pose(procedural_model, shape, KINECT_V1, rng) for _ in range(100)]
    yaw = np.array([p.rotation_deg[1] for p in narrow])
    assert np.abs(yaw).max() <= 20 and np.abs(yaw).max() > 15
    wide = [random_pose(procedural_model, shape, KINECT_V1, rng, (500.0, 1500.0), yaw_deg=(-60, 60))
            for _ in range(100)]
    assert np.abs([p.rotation_deg[1] for p in wide]).max() > 50
    tips = np.array([p.apply(shape[procedural_model.nose_tip][None])[0, 2] for p in wide])
    assert 500 <= tips.min() and tips.max() <= 1500 and np.ptp(tips) > 700


# ---- scene elements -------------------------------------------------------------------------

def test_torso_hangs_from_the_head(procedural_model):
    bare, truth = scan(procedural_model)
    body, _ = scan(procedural_model, Scene(torso=True))
    u, v = px(truth, "nose_tip")
    column = body[v:, u].astype(float)
    # From the nose down to the bottom of the image: face, chin, neck, chest, never the background.
    assert (column > NOSE_MM - 50).all() and (column < NOSE_MM + 300).all()
    assert (bare[-20:, u] == 1800).all()  # without the torso the head floats
    chest = (body[-1] > 0) & (body[-1] < NOSE_MM + 300)
    assert chest.sum() * (NOSE_MM + 100) / KINECT_V1.fx > 300  # shoulders about 380 mm wide


def test_wall_is_a_large_plane_behind(procedural_model):
    image, truth = scan(procedural_model, Scene(backdrop="wall"), sensor=SensorModel())
    behind = truth["scene_draws"]["wall"]["behind_nose_mm"]
    assert 300 <= behind <= 900
    wall = image > NOSE_MM + 250
    assert wall.mean() > 0.6
    rows, cols = np.nonzero(wall)
    points = backproject(KINECT_V1, cols, rows, image[wall].astype(float))
    centred = points - points.mean(axis=0)
    residual = np.linalg.svd(centred, full_matrices=False)[2][-1] @ centred.T
    assert np.sqrt(np.mean(residual ** 2)) < 6.0  # a plane, up to the sensor's noise


def floating(image: np.ndarray, gap_mm: float = 40.0) -> int:
    """Pixels strictly between their two horizontal or two vertical neighbours, > gap_mm from
    both: points floating in mid-air between a foreground and a background."""
    z = image.astype(float)
    count = np.zeros(z.shape, bool)
    for a, b, c in ((z[:, :-2], z[:, 1:-1], z[:, 2:]), (z[:-2], z[1:-1], z[2:])):
        lo, hi = np.minimum(a, c), np.maximum(a, c)
        inside = (a > 0) & (b > 0) & (c > 0) & (b > lo + gap_mm) & (b < hi - gap_mm)
        if a.shape[0] == z.shape[0]:
            count[:, 1:-1] |= inside
        else:
            count[1:-1] |= inside
    return int(count.sum())


def test_flying_pixels_float_between_head_and_wall(procedural_model):
    hard, _ = scan(procedural_model, Scene(torso=True, backdrop="wall", flying_pixels=0.6),
                   sensor=SensorModel())
    sharp, _ = scan(procedural_model, Scene(torso=True, backdrop="wall"), sensor=SensorModel())
    assert floating(hard) > 100
    assert floating(sharp) < 5


def test_kinect_v1_projector_shadow_left_of_the_head(procedural_model):
    image, truth = scan(procedural_model, Scene(backdrop="wall"), sensor=SensorModel(noise=False))
    _, v = px(truth, "nose_tip")
    row = image[v]
    head = np.nonzero((row > 0) & (row < NOSE_MM + 200))[0]
    left, right = row[head[0] - 12:head[0] - 2], row[head[-1] + 3:head[-1] + 13]
    assert (left == 0).all()     # the projector (at +x) cannot light the wall just left of the head
    assert (right > 0).mean() > 0.8


def test_glasses_in_front_of_the_eyes(procedural_model):
    bare, truth = scan(procedural_model)
    glasses, truth_g = scan(procedural_model, Scene(glasses=True))
    gap = truth_g["scene_draws"]["glasses"]["in_front_of_eye_corners_mm"]
    assert 12 <= gap <= 18
    for side in ("right", "left"):
        (u0, v0), (u1, v1) = px(truth, f"eye_outer_{side}"), px(truth, f"eye_inner_{side}")
        box = np.s_[min(v0, v1) - 25:max(v0, v1) + 25, min(u0, u1) - 15:max(u0, u1) + 15]
        nearer = bare[box].astype(float) - glasses[box] > 8.0
        assert nearer.sum() > 50  # the rim, well in front of the eye
    assert (glasses.astype(float) - bare <= 0).all()  # a frame adds surface, never removes it


def test_lenses_are_holes_on_some_draws(procedural_model):
    # A 200 x 200 crop around the face keeps this fast.
    crop = KINECT_V1.shifted(220, 140, 200, 200)
    outcomes = set()
    for seed in range(8):
        image, truth = scan(procedural_model, Scene(glasses=True), seed=seed, sensor=SensorModel(),
                            intrinsics=crop)
        holes = truth["scene_draws"]["glasses"]["lens_holes"]
        u = int(np.mean([truth["landmarks_px"][f"eye_{k}_right"][0] for k in ("outer", "inner")]))
        v = int(np.mean([truth["landmarks_px"][f"eye_{k}_right"][1] for k in ("outer", "inner")]))
        lens = image[v - 4:v + 5, u - 4:u + 5]
        assert (lens == 0).mean() > 0.95 if holes else (lens == 0).mean() < 0.5
        outcomes.add(holes)
    assert outcomes == {True, False}


def test_beard_changes_depth_only_below_the_mouth(procedural_model):
    bare, truth = scan(procedural_model)
    beard, _ = scan(procedural_model, Scene(beard_mm=15.0))
    changed = np.abs(beard.astype(float) - bare) > 0.5
    mouth_v = min(truth["landmarks_px"]["mouth_right"][1], truth["landmarks_px"]["mouth_left"][1])
    rows = np.nonzero(changed)[0]
    assert changed.sum() > 1000
    assert rows.min() >= mouth_v - 3
    assert (beard[changed].astype(float) < bare[changed]).mean() > 0.9  # hair lies on the skin


def test_fringe_hangs_over_the_forehead_down_to_the_brows(procedural_model):
    bare, truth = scan(procedural_model)
    fringe, _ = scan(procedural_model, Scene(fringe_mm=15.0))
    changed = np.abs(fringe.astype(float) - bare) > 0.5
    eye_v = np.mean([truth["landmarks_px"][k][1] for k in truth["landmarks_px"] if k.startswith("eye")])
    rows = np.nonzero(changed)[0]
    assert changed.sum() > 1000
    assert eye_v - 25 < rows.max() < eye_v  # the strands end over the eyes, some near the brows


def test_hand_is_in_front_of_the_face(procedural_model):
    bare, _ = scan(procedural_model)
    hand, truth = scan(procedural_model, Scene(hand=True))
    face = (bare > 0) & (bare < NOSE_MM + 150)
    covered = face & (bare.astype(float) - hand > 20.0)  # the 20 mm gap in front of the skin
    assert covered.sum() * (NOSE_MM / KINECT_V1.fx) ** 2 > 0.15 * 90 * 180 * np.pi / 4
    assert covered.sum() < 0.9 * face.sum()  # only partly over the face
    assert truth["scene_draws"]["hand"]["over"].split("_")[0] in ("cheek", "mouth", "chin")


def test_kinect_v2_is_not_quantised(procedural_model):
    def on_disparity_steps(image):
        z = image[(image > NOSE_MM - 10) & (image < NOSE_MM + 150)].astype(float)
        return np.mean(np.round(quantise_disparity(z)) == z)

    v1, _ = scan(procedural_model, Scene(), sensor=SensorModel())
    v2, _ = scan(procedural_model, Scene(camera="kinect-v2"), sensor=SensorModel(), intrinsics=KINECT_V2)
    assert v2.shape == (424, 512)
    assert on_disparity_steps(v1) > 0.99
    assert on_disparity_steps(v2) < 0.8


def test_kinect_v2_noise_is_about_a_millimetre(procedural_model):
    clean, _ = scan(procedural_model, Scene(camera="kinect-v2"), intrinsics=KINECT_V2)
    noisy, _ = scan(procedural_model, Scene(camera="kinect-v2"), intrinsics=KINECT_V2,
                    sensor=SensorModel(quantise=False, holes=False))
    face = (clean > 0) & (clean < NOSE_MM + 60) & (noisy > 0)
    assert 0.9 < np.std(noisy[face].astype(float) - clean[face]) < 2.0


def test_yaw_60_still_shows_the_nose_tip(procedural_model):
    sensor = SensorModel(holes=False)
    turned, truth = scan(procedural_model, Scene(torso=True, backdrop="wall"), sensor=sensor, yaw_deg=60.0)
    u, v = px(truth, "nose_tip")
    assert abs(np.median(turned[v - 1:v + 2, u - 1:u + 2]) - truth["nose_tip_mm"][2]) < 10
    np.testing.assert_allclose(truth["nose_tip_mm"], [0.0, 0.0, NOSE_MM], atol=1e-6)

    def face_pixels(yaw):  # pixels where a vertex of the face's crop region is seen
        image, _ = scan(procedural_model, Scene(), yaw_deg=yaw)
        cam = frontal(procedural_model, yaw).apply(procedural_model.mean[procedural_model.regions["crop"]])
        u, v = np.round(project(KINECT_V1, cam)).astype(int).T
        seen = np.abs(image[v, u].astype(float) - cam[:, 2]) < 3.0
        return len(set(zip(u[seen], v[seen])))

    assert face_pixels(60.0) < 0.8 * face_pixels(0.0)


# ---- random scenes, truth and every model ---------------------------------------------------

def test_random_scene_is_hard_and_varied():
    rng = np.random.default_rng(1)
    scenes = [random_scene(rng, camera="kinect-v2") for _ in range(60)]
    assert all(s.torso and s.camera == "kinect-v2" and 0.3 <= s.flying_pixels <= 0.6 for s in scenes)
    assert {s.backdrop for s in scenes} <= set(BACKDROPS) and len({s.backdrop for s in scenes}) >= 2
    for field in ("glasses", "hand"):
        share = np.mean([getattr(s, field) for s in scenes])
        assert 0.1 < share < 0.6
    assert 0.1 < np.mean([s.beard_mm > 0 for s in scenes]) < 0.6
    with pytest.raises(ValueError):
        Scene(camera="kinect-v3")
    with pytest.raises(ValueError):
        replace(Scene(), flying_pixels=1.5)


def test_truth_of_a_scene_is_json(procedural_model):
    scene = random_scene(np.random.default_rng(3))
    image, truth = synthesize(procedural_model, rng=np.random.default_rng(3), scene=scene)
    assert image.dtype == np.uint16 and image.shape == (480, 640)
    assert truth["scene"] == asdict(scene)
    assert {"landmarks_px", "pose", "nose_tip_mm", "scene_draws"} <= set(truth)
    json.dumps(truth)


def test_full_scene_without_landmarks(procedural_model):
    # A model without landmark names: the guesses from the nose tip must place everything.
    bare = replace(procedural_model, landmarks={})
    plain, _ = scan(bare)
    image, _ = scan(bare, Scene(torso=True, backdrop="chair", glasses=True, beard_mm=10, fringe_mm=10,
                                hand=True))
    assert image.shape == (480, 640)
    assert (plain.astype(float) - image > 8).sum() > 2000


def test_full_scene_of_ict(ict_model):
    scene = Scene(torso=True, backdrop="chair", flying_pixels=0.4, fringe_mm=12, beard_mm=10,
                  glasses=True, hand=False)
    bare, truth = scan(ict_model)
    image, _ = scan(ict_model, scene)
    changed = np.abs(image.astype(float) - bare) > 5
    u, v = px(truth, "eye_outer_right")
    assert changed[v - 20:v + 20, u - 20:u + 20].any()   # the glasses
    assert changed[-50:].mean() > 0.3                    # the torso and the chair


# ---- frames without a face ------------------------------------------------------------------

@pytest.mark.parametrize("kind", NON_FACE_KINDS)
def test_non_face_frames(kind):
    image = synthesize_non_face(kind, rng=np.random.default_rng(4))
    assert image.dtype == np.uint16 and image.shape == (480, 640)
    valid = image[image > 0].astype(float)
    assert len(valid) > 0.5 * image.size and valid.max() <= 4000
    if kind == "ball":
        near = image[(image > 0) & (image < valid.min() + 150)]
        assert 0.01 * image.size < len(near) < 0.25 * image.size  # one head-sized blob
        assert 500 <= valid.min() <= 1000
    if kind == "wall":
        assert 500 <= np.median(valid) <= 1700


def test_non_face_kinect_v2_and_bad_kind():
    image = synthesize_non_face("room", rng=np.random.default_rng(0), intrinsics=KINECT_V2,
                                camera="kinect-v2")
    assert image.shape == (424, 512) and (image > 0).mean() > 0.5
    with pytest.raises(ValueError):
        synthesize_non_face("face", rng=np.random.default_rng(0))


def test_a_smile_moves_the_mouth_corners_and_leaves_the_eyes(procedural_model):
    """synth.smile_offsets, the expression no model here can make: each mouth corner drawn up and
    outward by about the amount, nothing above the eyes moved; synthesize records it."""
    from pointface.synth import smile_offsets

    m = procedural_model
    offsets = smile_offsets(m, m.mean, 8.0)
    for name, side in (("mouth_right", -1), ("mouth_left", 1)):
        corner = offsets[m.landmarks[name]]
        assert corner[1] > 3.0 and side * corner[0] > 3.0 and np.linalg.norm(corner) > 6.0
    eye_y = np.mean([m.mean[m.landmarks[k], 1] for k in m.landmarks if k.startswith("eye")])
    assert np.abs(offsets[m.mean[:, 1] > eye_y]).max() < 0.05
    assert np.linalg.norm(offsets[m.nose_tip]) < 0.1 * 8.0  # the cheeks rise beside it

    bare, truth = scan(m)
    smiling, smile_truth = synthesize(m, rng=np.random.default_rng(0), coefficients=np.zeros(0),
                                      pose=frontal(m), intrinsics=KINECT_V1, sensor=CLEAN, smile_mm=8.0)
    changed = np.abs(smiling.astype(float) - bare) > 1.5  # whole mm: a rounding flips by 1
    eye_v = np.mean([truth["landmarks_px"][k][1] for k in truth["landmarks_px"] if k.startswith("eye")])
    assert changed.sum() > 100 and np.nonzero(changed)[0].min() > eye_v
    assert smile_truth["smile_mm"] == 8.0 and truth["smile_mm"] == 0.0
    for bad in (-2.0, float("nan")):
        with pytest.raises(ValueError, match="smile_mm"):
            synthesize(m, rng=np.random.default_rng(0), smile_mm=bad)
