"""Finding the face: synthetic frames with traps, real Kinect v2 crops near their labels, the
real PCL Kinect v1 frame (person with torso), and frames without a face."""
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED

from pointface.camera import KINECT_V1, load_intrinsics_json, project
from pointface.depth import DepthMap, check_depth_map, load_depth
from pointface.fitting import FitOptions, fit
from pointface.localise import clean, localise, segments

DATA = Path(__file__).resolve().parents[1] / "data"   # real frames shipped with the project
PCL = DATA / "pcl-person-kinect1" / "person_depth_mm.png"


def _nose_px(model, pose):
    return project(KINECT_V1, pose.apply(model.mean[[model.nose_tip]]))[0]


def test_face_region_holds_the_nose(procedural_model, synthetic_scan):
    scan, truth = synthetic_scan
    found = localise(DepthMap(check_depth_map(scan), KINECT_V1), procedural_model)
    assert found.found, found.reasons
    u, v = truth["landmarks_px"]["nose_tip"]
    ox, oy = found.face.offset
    assert 0 <= u - ox < found.face.shape[1] and 0 <= v - oy < found.face.shape[0]
    assert 3000 < found.face.valid.sum() < 30000  # a face at 0.75 m is ~115 x 155 px
    assert np.hypot(*(_nose_px(procedural_model, found.best.pose) - [u, v])) < 8


def test_nose_is_found_when_hair_is_nearer_than_the_nose(procedural_model):
    """A head tilted back under 15 mm of hair: the hair on the forehead is the nearest point of
    the scan, yet the verified hypothesis puts the nose where it is."""
    from pointface.pose import Pose
    from pointface.synth import random_pose, synthesize

    coefficients = np.zeros(procedural_model.n_components)
    base = random_pose(procedural_model, procedural_model.instance(coefficients), KINECT_V1,
                       np.random.default_rng(0))
    scan, truth = synthesize(procedural_model, rng=np.random.default_rng(5), coefficients=coefficients,
                             pose=Pose((15.0, 0.0, 0.0), base.translation_mm, 1.0), hair_mm=15.0)
    depth = DepthMap(check_depth_map(scan), KINECT_V1)
    tip = np.array(truth["landmarks_px"]["nose_tip"])
    nearest = np.unravel_index(np.argmin(np.where(depth.valid, depth.depth_mm, np.inf)), depth.shape)
    assert np.hypot(*(np.array(nearest[::-1]) - tip)) > 30  # the trap is real
    found = localise(depth, procedural_model)
    assert found.found and np.hypot(*(_nose_px(procedural_model, found.best.pose) - tip)) < 8


def test_flying_pixels_are_cleaned_and_surfaces_cut_at_depth_steps():
    d = np.zeros((60, 80))
    d[:, :40] = 800.0
    d[:, 40:] = 1500.0
    d[30, 40] = 1150.0  # a mixed pixel between the two
    depth = clean(DepthMap(d, KINECT_V1))
    assert depth.depth_mm[30, 40] == 0 and depth.depth_mm[30, 10] == 800
    labels, n = segments(depth)
    assert n == 2 and labels[5, 5] != labels[5, 70]


@pytest.fixture(scope="module")
def packaged_model():
    from pointface.models import load_model

    return load_model("default")


def test_coarse_surroundings_match_full_resolution(procedural_model, synthetic_scan, monkeypatch):
    """A 640x480 frame's surroundings are smoothed on 3x3 cells: the nose candidates and their
    prominence are those of the full-resolution filters (within 1 mm, 1 px)."""
    import pointface.localise as localise_module

    scan, _ = synthetic_scan
    depth = clean(DepthMap(check_depth_map(scan), KINECT_V1))
    labels, _ = segments(depth)
    coarse = localise_module.nose_candidates(depth, labels, 5)
    monkeypatch.setattr(localise_module, "COARSE_SIGMA_PX", 1e9)  # one cell per pixel
    full = localise_module.nose_candidates(depth, labels, 5)
    assert len(coarse) == len(full) >= 1
    for (p, u, v), (q, uq, vq) in zip(coarse, full):
        assert abs(p - q) < 1.0 and abs(u - uq) <= 1 and abs(v - vq) <= 1


@pytest.mark.parametrize("frame", ["person01_07.png", "person03_24.png", "person05_33.png"])
def test_real_kinect2_frame_is_fitted_near_its_labelled_nose(packaged_model, frame):
    """Real Kinect v2 crops (data/kinect2-faces) with hand-labelled noses: the default model
    fits them (status ok, as `make demo` needs) with the nose within 10 mm of the label."""
    model = packaged_model
    depth, label = _labelled_frame(DATA / "kinect2-faces" / frame)
    result = fit(depth, model, FitOptions(components=20))
    assert result.ok, result.reasons
    assert _nose_error_mm(model, result, depth, label) < 10.0


def _labelled_frame(path):
    """A Kinect v2 crop (skipped when absent: ../shared may be) with its sidecar intrinsics, and
    its hand-labelled nose pixel (u, v)."""
    if not path.exists():
        pytest.skip(f"{path} is absent")
    depth = load_depth(path, load_intrinsics_json(path.with_name(path.stem + ".intrinsics.json")))
    return depth, json.loads(path.with_name(path.stem + ".landmarks.json").read_text())["nose_tip"]


def _nose_error_mm(model, result, depth, label) -> float:
    """The fitted nose tip's distance (mm) from the labelled pixel back-projected with the median
    depth of its 3x3 neighbourhood."""
    from pointface.camera import backproject

    nose = result.pose.apply(model.instance(result.shape_coefficients)[[model.nose_tip]])[0]
    u, v = int(label[0]), int(label[1])
    window = depth.depth_mm[v - 1:v + 2, u - 1:u + 2]
    target = backproject(depth.intrinsics, np.array([label[0]]), np.array([label[1]]),
                         np.array([np.median(window[window > 0])]))[0]
    return float(np.linalg.norm(nose - target))


def test_noisy_real_frame_passes_on_its_best_hypothesis(packaged_model):
    """person03/41 (Kinect v2): a good fit (3 mm from the labelled nose) whose robust residual,
    2.9 mm, is beyond the fallbacks' 2.5 mm limit; it started from the localiser's best frontal
    hypothesis, which is allowed 3.0 mm (quality.QualityLimits)."""
    from pointface.fitting.quality import QualityLimits

    depth, label = _labelled_frame(SHARED / "data" / "kinect2-faces" / "person03" / "41.png")
    result = fit(depth, packaged_model, FitOptions(components=20))
    assert result.ok, result.reasons
    assert result.localisation["face_hypothesis"] == 0  # the first choice, not a fallback
    assert result.checks["robust_residual_mm"] > QualityLimits().max_robust_residual_mm
    assert _nose_error_mm(packaged_model, result, depth, label) < 10.0


def test_fallback_hypotheses_keep_the_tighter_residual_limit(ict_model):
    """person06/06 with the full ICT model: the best hypothesis's fit fails the nose check, and a
    later one fits a face 92 mm off at a robust residual of 2.8 mm, within the first choice's
    3.0 mm (sessions 6 and 13 tried 3.0 mm for every fit and saw it pass). Judged as the
    fallback it is, it must not be reported as a face."""
    depth, label = _labelled_frame(SHARED / "data" / "kinect2-faces" / "person06" / "06.png")
    result = fit(depth, ict_model, FitOptions(components=20))
    assert not result.ok or _nose_error_mm(ict_model, result, depth, label) < 20.0


def test_a_nose_behind_occluders_needs_a_tight_fit(procedural_model):
    """person06/05 with the procedural model, which does not fit real faces: the fit ends 90 mm
    off, behind the real face, and the nose check finds no nose at its nose. Without the scan in
    front of the fitted face (the real face, taken for an occluder) a tuft 6 mm from the fitted
    nose stands out by 17 mm; the fit's robust residual (1.8 mm) keeps it from that second look
    (session 22: with it, 7 such fits 16-100 mm off passed)."""
    from pointface.fitting.quality import QualityLimits

    depth, _ = _labelled_frame(SHARED / "data" / "kinect2-faces" / "person06" / "05.png")
    result = fit(depth, procedural_model, FitOptions(components=20))
    assert not result.ok
    # What is guarded: refused by the nose check alone, the residual above the second look's limit.
    assert [r for r in result.reasons if "no nose" in r] == list(result.reasons)
    c = result.checks
    assert c["robust_residual_mm"] > QualityLimits().max_residual_behind_occluders_mm * c["noise_factor"]


def test_profile_pass_fits_a_face_the_frontal_pass_missed(packaged_model):
    """person03/48 (Kinect v2, mouth wide open, the head turning): the frontal pass's two
    hypotheses lie 30-50 px from the nose and fail; the profile pass's candidates find it, and
    its fit, turned 34 deg, puts the nose 3 mm from the label. Until session 14 what the
    profile pass fitted turned less than 40 deg was refused."""
    depth, label = _labelled_frame(SHARED / "data" / "kinect2-faces" / "person03" / "48.png")
    result = fit(depth, packaged_model, FitOptions(components=20))
    assert result.ok, result.reasons
    assert abs(result.localisation["best"]["start_yaw_deg"]) == 50.0  # a profile start
    assert _nose_error_mm(packaged_model, result, depth, label) < 10.0


def test_real_kinect1_person_frame_is_not_fitted_on_the_shoulder(packaged_model):
    """A seated person, head in profile: the fit once landed on the shoulder with exit 0. Now
    either the head is fitted or the frame is refused; the shoulder never passes as a face."""
    model = packaged_model
    k = load_intrinsics_json(PCL.with_name(PCL.stem + ".intrinsics.json"))
    result = fit(load_depth(PCL, k), model, FitOptions(components=20))
    u, v = project(k, result.pose.apply(model.mean[[model.nose_tip]]))[0] if result.ok else (0, 0)
    assert not result.ok or (200 < u < 340 and 150 < v < 320)  # the head, not the shoulder


@pytest.mark.parametrize("kind", ["wall", "ball", "torso", "room"])
def test_non_faces_are_never_fitted_faces(procedural_model, kind):
    from pointface.synth import synthesize_non_face

    for seed in range(2):
        scan = synthesize_non_face(kind, rng=np.random.default_rng(seed))
        result = fit(DepthMap(check_depth_map(scan), KINECT_V1), procedural_model,
                     FitOptions(components=20))
        assert not result.ok and result.reasons
        # Nothing head-shaped at all: the localiser says no face on seed 0; with 10 candidates
        # one of seed 1's passes its quick test and the fit's checks refuse it.
        if kind == "room" and seed == 0:
            assert result.status == "no-face"
        json.dumps(result.to_dict(), allow_nan=False)  # no NaN even when nothing was fitted


def test_checks_refuse_a_face_placed_beside_the_face(procedural_model, synthetic_scan):
    """The quality checks on their own (fitting/quality.py): the aligned mean face passes, the
    same face 40 mm higher (on the forehead) does not."""
    from pointface.fitting.icp import coarse_align
    from pointface.fitting.problem import FitProblem
    from pointface.fitting.quality import assess
    from pointface.pose import Pose

    scan, _ = synthetic_scan
    found = localise(DepthMap(check_depth_map(scan), KINECT_V1), procedural_model)
    problem = FitProblem(found.face, procedural_model, FitOptions(components=5), 100.0)
    pose, info = coarse_align(problem, found.best.pose)
    alpha, beta = np.zeros(5), np.zeros(0)
    status, reasons, _ = assess(problem, pose, alpha, beta, info["icp_fitness"],
                                problem.metrics(pose, alpha))
    assert status == "ok", reasons
    x, y, z = pose.translation_mm
    higher = Pose(pose.rotation_deg, (x, y - 40.0, z), pose.scale)
    status, reasons, _ = assess(problem, higher, alpha, beta, info["icp_fitness"],
                                problem.metrics(higher, alpha))
    assert status == "implausible" and reasons


def test_nose_prominence_is_high_at_the_nose_and_low_on_the_forehead(procedural_model, synthetic_scan):
    """The measure behind the fit's nose check: is there a nose in the scan where a fit put one?"""
    from pointface.localise import nose_prominence
    from pointface.pose import Pose

    scan, truth = synthetic_scan
    found = localise(DepthMap(check_depth_map(scan), KINECT_V1), procedural_model)
    shape = procedural_model.instance(truth["shape_coefficients"])
    nose = Pose.from_dict(truth["pose"]).apply(shape[[procedural_model.nose_tip]])[0]
    assert nose_prominence(found.face, nose) >= 12.0
    assert nose_prominence(found.face, nose + [0.0, -45.0, 10.0]) < 12.0


def test_expression_is_fitted_by_default_where_the_model_has_it(packaged_model):
    """Real faces open their mouths: with default options the packaged model's jawOpen is fitted
    apart from the identity."""
    from pointface.synth import synthesize

    scan, _ = synthesize(packaged_model, rng=np.random.default_rng(8), expression=[0.6, 0, 0])
    result = fit(DepthMap(check_depth_map(scan), KINECT_V1), packaged_model)
    assert result.ok and len(result.expression_coefficients) == 3
    assert result.expression_coefficients[0] > 0.3


@pytest.mark.parametrize("seed, yaw_deg", [(0, -56.0), (2, 50.0)])
def test_face_turned_50_to_60_degrees_is_fitted_by_the_profile_pass(packaged_model, seed, yaw_deg):
    """Turned this far, the near cheek is nearer the camera than the nose: the frontal
    candidates miss it, the candidates prominent along a turned axis find it (on 12 of 16 such
    clean scans; the hard-simulation benchmark has the harder ones)."""
    from pointface.localise import LocaliseOptions
    from pointface.pose import Pose
    from pointface.synth import random_pose, synthesize

    rng = np.random.default_rng(seed)
    alpha = np.clip(rng.standard_normal(packaged_model.n_components), -2, 2)
    base = random_pose(packaged_model, packaged_model.instance(alpha), KINECT_V1, rng)
    scan, _ = synthesize(packaged_model, rng=rng, coefficients=alpha,
                         pose=Pose((0.0, yaw_deg, 0.0), base.translation_mm, 1.0))
    depth = DepthMap(check_depth_map(scan), KINECT_V1)
    result = fit(depth, packaged_model, FitOptions(components=20))
    assert result.ok, result.reasons
    assert abs(result.pose.rotation_deg[1] - yaw_deg) < 6.0
    frontal_only = fit(depth, packaged_model, FitOptions(components=20),
                       localise_options=LocaliseOptions(profile_yaws_deg=()))
    assert not frontal_only.ok


@pytest.mark.parametrize("profiles", [False, True])
def test_localisation_is_the_same_to_the_bit_on_one_or_two_threads(packaged_model, monkeypatch, profiles):
    """Hypotheses are verified on several Python threads at once (threads.verification_threads);
    each ICP still runs on one Open3D thread and the hypotheses keep their order, so the number
    of threads, or Open3D's own threads being allowed, changes nothing."""
    import open3d as o3d

    from pointface.synth import random_scene, synthesize
    from pointface.threads import _cores

    rng = np.random.default_rng(11)
    scan, _ = synthesize(packaged_model, rng=rng, scene=random_scene(rng, "kinect-v1"))
    depth = DepthMap(check_depth_map(scan), KINECT_V1)
    found = {}
    limit = getattr(o3d.utility, "set_max_threads", lambda n: None)
    before = o3d.utility.get_max_threads() if hasattr(o3d.utility, "get_max_threads") else 0
    limit(0)  # a library user's process: Open3D may use every core
    try:
        for threads in ("1", "2", "2"):
            monkeypatch.setenv("POINTFACE_THREADS", threads)
            loc = localise(depth, packaged_model, profiles=profiles)
            found.setdefault(threads, []).append((loc.hypotheses, [h for h, _ in loc.faces]))
    finally:
        limit(0 if before >= _cores() else before)
    assert len(found["1"][0][0]) > 5 and found["1"][0] == found["2"][0] == found["2"][1]


def test_icps_on_several_threads_share_one_open3d_thread_limit():
    """Python threads inside `one_open3d_thread` at once all run Open3D on one thread; the
    limit before comes back only when the last of them leaves."""
    import threading

    import open3d as o3d

    from pointface.threads import _cores, one_open3d_thread

    if not hasattr(o3d.utility, "set_max_threads"):
        pytest.skip("Open3D < 0.19 has no thread limit of its own")
    before = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(0)
    inside, leave, seen = threading.Event(), threading.Event(), []

    def other():
        with one_open3d_thread():
            inside.set()
            leave.wait(10)

    try:
        worker = threading.Thread(target=other)
        worker.start()
        inside.wait(10)
        with one_open3d_thread():
            seen.append(o3d.utility.get_max_threads())
        seen.append(o3d.utility.get_max_threads())  # the other thread still holds it
        leave.set()
        worker.join(10)
        seen.append(o3d.utility.get_max_threads())
    finally:
        leave.set()
        o3d.utility.set_max_threads(0 if before >= _cores() else before)
    assert seen == [1, 1, _cores()]


@pytest.mark.parametrize("value, expected", [("3", 3), ("0", None), ("", None), (" 2 ", 2)])
def test_verification_threads_follow_pointface_threads(monkeypatch, value, expected):
    from pointface.threads import _cores, verification_threads

    monkeypatch.setenv("POINTFACE_THREADS", value)
    assert verification_threads() == (expected or _cores())


@pytest.mark.parametrize("value", ["two", "-1", "1.5"])
def test_a_bad_pointface_threads_is_refused_in_one_line(monkeypatch, value):
    from pointface.errors import InputError
    from pointface.threads import verification_threads

    monkeypatch.setenv("POINTFACE_THREADS", value)
    with pytest.raises(InputError, match="POINTFACE_THREADS"):
        verification_threads()


def test_a_noisy_far_wall_does_not_crowd_the_nose_out_of_the_candidates(packaged_model):
    """A Kinect v1 wall at 2.1 m has sigma 6.7 mm (FORMATS.md) per pixel, quantised in 1/8 px
    of disparity: its single pixels stand out by ~29 mm, more than this nose (20-28 mm), and took
    every candidate place. Ranked less the local noise, the nose comes first and the face fits."""
    from pointface.localise import NOISE_PENALTY, nose_candidates
    from pointface.synth import synthesize

    model = packaged_model
    scan, truth = synthesize(model, rng=np.random.default_rng(3))
    rng = np.random.default_rng(3)
    disparity = 8 * 75.0 * 580.0  # mm x 1/8 px: baseline 75 mm, focal 580 px
    wall = disparity / np.round(disparity / (2100.0 + rng.normal(0, 6.7, scan.shape)))
    depth = DepthMap(np.where((scan > 0) & (scan < 1500), scan, wall), KINECT_V1, "face before a noisy wall")
    nose = np.array(truth["landmarks_px"]["nose_tip"])
    cleaned = clean(depth)
    labels, _ = segments(cleaned)

    def rank(penalty):
        candidates = nose_candidates(cleaned, labels, 10, noise_penalty=penalty)
        return [i for i, (_, u, v) in enumerate(candidates) if np.hypot(u - nose[0], v - nose[1]) < 8]

    assert rank(0.0) == []  # the trap is real: the wall's pixels outrank the nose
    assert rank(NOISE_PENALTY) == [0]
    result = fit(depth, model)
    assert result.ok, result.reasons
    fitted = result.pose.apply(model.instance(result.shape_coefficients)[[model.nose_tip]])[0]
    assert np.linalg.norm(fitted - np.array(truth["nose_tip_mm"])) < 3.0
