import json

import numpy as np
import pytest

from pointface.camera import KINECT_V1, KINECT_V2
from pointface.depth import DepthMap, check_depth_map, preprocess
from pointface.errors import InputError
from pointface.evaluation import shape_rmse
from pointface.fitting import FitOptions, fit
from pointface.synth import synthesize


def _scan(model, seed, **kwargs):
    scan, truth = synthesize(model, rng=np.random.default_rng(seed), **kwargs)
    return preprocess(DepthMap(check_depth_map(scan), KINECT_V1)), truth


def _located(model, seed, **kwargs):
    """The face region the localiser finds and its start pose, for tests of the later stages."""
    from pointface.localise import localise

    frame, truth = _scan(model, seed, **kwargs)
    found = localise(frame, model)
    assert found.found, found.reasons
    return found.face, found.best.pose, truth


def _pose_error(result, truth):
    rot = np.abs(np.subtract(result.pose.rotation_deg, truth["pose"]["rotation_deg"])).max()
    return rot


def test_gauss_newton_recovers_pose_and_lowers_error(procedural_model):
    face, truth = _scan(procedural_model, 21)
    result = fit(face, procedural_model, FitOptions(method="gauss-newton", components=20))
    assert _pose_error(result, truth) < 2.0
    assert result.metrics["relative_error_percent"] < 0.85 * result.initial_metrics["relative_error_percent"]
    assert result.metrics["rmse_mm"] < 2.5
    assert result.timings["fit_s"] > 0
    d = result.to_dict()
    assert {"shape_coefficients", "pose", "metrics", "method", "model", "timings"} <= set(d)


def test_gauss_newton_recovers_ict_shape(ict_model):
    face, truth = _scan(ict_model, 4)
    result = fit(face, ict_model, FitOptions(method="gauss-newton", components=20))
    true_alpha = truth["shape_coefficients"]
    assert shape_rmse(ict_model, result.shape_coefficients, true_alpha) < \
        0.6 * shape_rmse(ict_model, np.zeros(1), true_alpha)
    assert _pose_error(result, truth) < 2.0


def test_hair_pulls_nothing_out_of_shape(procedural_model):
    """The same face and noise with and without 10 mm of hair over the forehead: the hair is
    found as an occluder and the shape comes out nearly as well (before: 2.6 mm against 0.6)."""
    rmse, occluded = [], []
    for hair_mm in (0.0, 10.0):
        face, truth = _scan(procedural_model, 31, hair_mm=hair_mm)
        result = fit(face, procedural_model, FitOptions(components=20))
        rmse.append(shape_rmse(procedural_model, result.shape_coefficients, truth["shape_coefficients"]))
        occluded.append(result.convergence["occluded_pixels"])
    assert rmse[1] <= 1.3 * rmse[0] + 0.1
    assert occluded[0] < 100 < 1000 < occluded[1]


def test_gauss_newton_gradient_matches_finite_differences(procedural_model):
    """The analytic Jacobians (rotation on SO(3), translation, scale, shape basis) against central
    differences of the robust cost on fixed correspondences, one-sided Tukey loss included."""
    from pointface.fitting import gauss_newton as gn
    from pointface.fitting.icp import coarse_align
    from pointface.fitting.problem import FitProblem
    from pointface.render import mesh_scene

    face, start, _ = _located(procedural_model, 21, hair_mm=10.0)
    problem = FitProblem(face, procedural_model, FitOptions(components=5), 100.0)
    pose, _ = coarse_align(problem, start)
    alpha = np.random.default_rng(0).normal(0.0, 0.5, 5)
    state = gn._State(pose.rotation, np.asarray(pose.translation_mm), 1.02, alpha, np.zeros(0))
    x_all = gn._posed(problem, state, problem.shape_block)
    normals = problem.vertex_normals(x_all)
    subset = np.arange(0, len(problem.crop), 3)
    visible = gn._visible(mesh_scene(x_all, problem.triangles), x_all[subset], normals[subset])
    schedule, level = gn.GaussNewtonSchedule(), gn.Level(3, 15.0, 1, occluder_k=3.0)
    _, jtr, cost, _, scale, corr = gn._linearise(
        problem, state, problem.shape_block, x_all, normals, subset, visible, problem.surface,
        problem.surface.valid, level, schedule)
    no_prior = np.zeros(12)

    def cost_at(delta):
        trial = state.updated(delta, 5, 0, (-3.0, 3.0))
        return gn._cost(problem, trial, problem.shape_block, corr, level, schedule, scale, no_prior)

    assert cost_at(np.zeros(12)) == pytest.approx(cost)
    steps = np.array([1e-6] * 3 + [1e-4] * 3 + [1e-6] + [1e-4] * 5)
    numeric = [(cost_at(np.eye(12)[i] * h) - cost_at(-np.eye(12)[i] * h)) / (2 * h)
               for i, h in enumerate(steps)]
    np.testing.assert_allclose(jtr, numeric, rtol=2e-3, atol=1e-3 * np.abs(jtr).max())


def test_a_problem_renders_each_instance_afresh_though_it_keeps_the_last_scene(procedural_model):
    """FitProblem keeps the last posed instance's ray-casting scene (a fit's metrics and checks
    cast rays at the same instance): another instance must get a scene of its own, and the
    same instance again the kept one."""
    from dataclasses import replace

    from pointface.fitting.problem import FitProblem
    from pointface.render import DepthRenderer

    face, start, _ = _located(procedural_model, 21)
    problem = FitProblem(face, procedural_model, FitOptions(components=5), 100.0)
    other = replace(start, translation_mm=tuple(np.add(start.translation_mm, (0.0, 0.0, 5.0))))
    alpha = np.full(5, 0.5)

    def fresh(pose, coefficients):
        return DepthRenderer(face.intrinsics, problem.u, problem.v).render(
            problem.posed(pose, coefficients), problem.triangles)

    first = problem.render(start, np.zeros(5))
    for pose, coefficients in ((other, alpha), (start, np.zeros(5)), (start, alpha)):
        np.testing.assert_array_equal(problem.render(pose, coefficients), fresh(pose, coefficients))
    assert problem.posed_scene(start, alpha)[1] is problem.posed_scene(start, alpha)[1]
    np.testing.assert_array_equal(first, fresh(start, np.zeros(5)))


def test_coarse_alignment_holds_a_turned_face_under_hair(ict_model):
    """Yaw -19 deg and 10 mm of hair: plain point-to-plane ICP once leapt off this face."""
    from pointface.fitting.icp import coarse_align
    from pointface.fitting.problem import FitProblem
    from pointface.pose import Pose

    face, start, truth = _located(ict_model, 1005, hair_mm=10.0)
    pose, info = coarse_align(FitProblem(face, ict_model, FitOptions(), 100.0), start)
    true_rotation = Pose.from_dict(truth["pose"]).rotation
    angle = np.degrees(np.arccos(np.clip((np.trace(pose.rotation.T @ true_rotation) - 1) / 2, -1, 1)))
    assert angle < 6.0 and info["icp_fitness"] > 0.5


def test_icp_is_repeatable_to_the_bit_with_open3d_threads_allowed(ict_model):
    """Open3D's TBB reductions sum in a thread-dependent order; pointface runs its ICPs on one
    thread so that the same scan always gives the same fit (threads.py)."""
    import open3d as o3d

    from pointface.fitting.icp import coarse_align
    from pointface.fitting.problem import FitProblem

    if not hasattr(o3d.utility, "set_max_threads"):
        pytest.skip("Open3D < 0.19 runs its registration on OpenMP threads (OMP_NUM_THREADS)")
    face, start, _ = _located(ict_model, 1005, hair_mm=10.0)
    problem = FitProblem(face, ict_model, FitOptions(), 100.0)
    before = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(0)  # every thread the machine has, as in a library user's process
    allowed = o3d.utility.get_max_threads()
    if allowed < 2:
        o3d.utility.set_max_threads(before)
        pytest.skip("one core: Open3D has no threads to split the work between")
    try:
        poses = {coarse_align(problem, start)[0].rotation.tobytes() for _ in range(12)}
        assert o3d.utility.get_max_threads() == allowed  # no limit again
        o3d.utility.set_max_threads(1)  # a limit the user set stays
        coarse_align(problem, start)
        assert o3d.utility.get_max_threads() == 1
    finally:
        o3d.utility.set_max_threads(before)
    assert len(poses) == 1


def test_expression_kept_out_of_identity(ict_model):
    scan, truth = synthesize(ict_model, rng=np.random.default_rng(8), expression=[0.6, 0, 0])
    face = preprocess(DepthMap(check_depth_map(scan), KINECT_V1))
    result = fit(face, ict_model, FitOptions(components=20, expression=True))
    assert len(result.shape_coefficients) == 20
    assert result.expression_coefficients[0] > 0.3  # jawOpen found, not folded into the shape


@pytest.mark.parametrize("method", ["crs2", "anneal"])
def test_search_methods_improve_on_the_mean_face(procedural_model, method):
    face, truth = _scan(procedural_model, 2)
    options = FitOptions(method=method, components=4, evaluations_per_phase=40, seed=1)
    result = fit(face, procedural_model, options)
    assert result.metrics["abs_error"] <= result.initial_metrics["abs_error"]
    assert result.convergence["evaluations"] <= 4 * 40 + 4
    # The seed makes the search repeatable, and so the whole fit (its ICPs run on one thread).
    again = fit(face, procedural_model, options)
    assert again.shape_coefficients == result.shape_coefficients
    from pointface.fitting.problem import FitProblem
    from pointface.fitting.search import search_fit

    problem = FitProblem(face, procedural_model, options, 100.0)
    start = result.pose
    runs = [search_fit(problem, start, method)[1] for _ in range(2)]
    np.testing.assert_allclose(runs[0], runs[1], rtol=1e-9, atol=1e-12)


def test_reference_points_enter_the_error(procedural_model):
    face, truth = _scan(procedural_model, 5)
    points = {k: truth["landmarks_px"][k] for k in ("nose_tip", "eye_inner_left", "eye_inner_right")}
    result = fit(face, procedural_model, FitOptions(components=10, landmarks_px=points))
    assert result.metrics["landmark_error_mm"] < 6.0


def test_unknown_method_and_landmark_refused(procedural_model):
    face, _ = _scan(procedural_model, 5)
    with pytest.raises(InputError, match="method 'simplex'"):
        fit(face, procedural_model, FitOptions(method="simplex"))
    with pytest.raises(InputError, match="no such landmark"):
        fit(face, procedural_model, FitOptions(landmarks_px={"chin_dimple": (300, 200)}))


def _turned_face(model, seed, yaw_deg):
    """(uint16 scan, true shape coefficients, true pose) of a random face alone, turned by yaw_deg."""
    from pointface.synth import random_pose

    rng = np.random.default_rng(seed)
    alpha = np.clip(rng.standard_normal(model.n_components), -3, 3)
    pose = random_pose(model, model.instance(alpha), KINECT_V1, rng, yaw_deg=(yaw_deg, yaw_deg),
                       pitch_deg=(0.0, 0.0), roll_deg=(0.0, 0.0))
    scan, _ = synthesize(model, rng=rng, coefficients=alpha, pose=pose)
    return scan, alpha, pose


def _hard_frame(model, seed):
    """(DepthMap, truth) of benchmarks/hard_sim.py's frame(model, seed) with its default options,
    drawn as it draws them: a random face of `model` in a hard scene (torso, wall or chair,
    flying pixels, occluders), Kinect v2 for odd seeds."""
    from pointface.synth import random_pose, random_scene

    rng = np.random.default_rng(seed)
    camera, k = ("kinect-v2", KINECT_V2) if seed % 2 else ("kinect-v1", KINECT_V1)
    alpha = np.clip(rng.standard_normal(model.n_components), -3, 3)
    pose = random_pose(model, model.instance(alpha), k, rng, nose_depth_mm=(500.0, 1500.0),
                       yaw_deg=(-60.0, 60.0), pitch_deg=(-20.0, 20.0), roll_deg=(-15.0, 15.0))
    scan, truth = synthesize(model, rng=rng, coefficients=alpha, pose=pose, intrinsics=k,
                             scene=random_scene(rng, camera))
    return DepthMap(check_depth_map(scan), k), truth


def _nose_error_mm(model, result, truth):
    """The fitted nose tip's distance (mm) from the true one."""
    nose = result.pose.apply(model.instance(result.shape_coefficients, result.expression_coefficients,
                                            vertices=[model.nose_tip]))[0]
    return float(np.linalg.norm(nose - truth["nose_tip_mm"]))


def test_a_nose_beside_a_hand_is_looked_for_without_the_hand(ict_model):
    """Hard simulation, seed 5055: a hand beside the nose is nearer than it and part of its
    surroundings, so the nose check found no nose where the fit put it, 1 mm from the true one
    (session 21: refused). Without the scan in front of the fitted face the nose is there."""
    depth, truth = _hard_frame(ict_model, 5055)
    result = fit(depth, ict_model, FitOptions(components=20))
    assert result.ok, result.reasons
    assert result.checks.get("nose_behind_occluders") is True
    assert _nose_error_mm(ict_model, result, truth) < 3.0


def test_a_face_fitted_19_mm_off_under_a_fringe_stays_refused(ict_model):
    """Hard simulation, seed 5088 (a fringe and glasses, turned 34 deg): the best hypothesis's fit
    ends 19 mm from the true nose, 3.5 mm off in shape, and the nose check finds no nose there.
    Looked for without the scan in front of the fitted face, a candidate 14 mm from the fitted
    nose stands out by 14.5 mm: with that second look at any fit and within 15 mm this fit
    passed. Two limits keep it refused: the second look is for fits with a robust residual
    within 1.5 mm (this one has 2.9 mm), and its nose must lie within 10 mm."""
    depth, _ = _hard_frame(ict_model, 5088)
    result = fit(depth, ict_model, FitOptions(components=20))
    assert not result.ok
    assert any(r.startswith("no nose in the scan") for r in result.reasons)


def test_a_face_turned_beyond_40_deg_keeps_its_fit_before_the_level_above_the_mouth(ict_model):
    """At 50 deg of yaw the face above the mouth shows one side: identity from it alone came out
    worse than from the whole visible face (hard simulation, 45-60 deg: median 1.37 -> 0.85 mm).
    From near the true pose the fit before the last level is returned as well, nearer the truth
    than the fit after it; it passes the checks, and moved 40 mm it does not. A frontal face has
    no such fit."""
    from pointface.fitting.fit import _passing_fit
    from pointface.fitting.gauss_newton import gauss_newton_fit
    from pointface.fitting.problem import FitProblem
    from pointface.localise import localise
    from pointface.pose import Pose

    options = FitOptions(components=20, expression=True).resolved()

    def fitted(yaw):
        scan, alpha, pose = _turned_face(ict_model, 0, yaw)
        found = localise(preprocess(DepthMap(check_depth_map(scan), KINECT_V1)), ict_model,
                         profiles=abs(yaw) > 45)
        problem = FitProblem(found.face, ict_model, options, 100.0)
        start = Pose((0.0, yaw + 5.0, 0.0), tuple(np.add(pose.translation_mm, (5.0, -5.0, 5.0))))
        _, after, _, info = gauss_newton_fit(problem, start)
        return problem, alpha, after, info.get("fit_before_level")

    assert fitted(10.0)[3] is None
    problem, alpha, after, before = fitted(-50.0)
    before_pose, before_alpha, before_beta = before
    assert shape_rmse(ict_model, before_alpha, alpha) < 0.8 * shape_rmse(ict_model, after, alpha)
    assert _passing_fit(problem, before, 0.9, None, True) is not None
    moved = Pose(before_pose.rotation_deg, tuple(np.add(before_pose.translation_mm, (0.0, 40.0, 0.0))))
    assert _passing_fit(problem, (moved, before_alpha, before_beta), 0.9, None, True) is None


def test_a_turned_fit_is_kept_only_when_the_last_level_passes_too(ict_model, procedural_model):
    """A frontal procedural head (outside ICT's span) at 1.24 m in a hard scene: no frontal
    hypothesis fits, and the profile pass fits it turned 42 deg. After the last level that fit
    fails the checks; the fit before it passed them 61 mm off at the nose when it was taken on
    its own (hard simulation, procedural heads by ICT, seed 8046; session 21). It stays refused.
    A face truly turned 48 deg passing both ways is reported with the fit before the last level."""
    depth, _ = _hard_frame(procedural_model, 8046)
    result = fit(depth, ict_model, FitOptions(components=20))
    assert not result.ok

    scan, alpha, _ = _turned_face(ict_model, 1, 48.0)
    result = fit(preprocess(DepthMap(check_depth_map(scan), KINECT_V1)), ict_model,
                 FitOptions(components=20))
    assert result.ok and result.convergence["fit_before_last_level"] is True
    assert shape_rmse(ict_model, result.shape_coefficients, alpha) < 1.0
    json.dumps(result.to_dict(), allow_nan=False)  # the fit before the level stays out of it
