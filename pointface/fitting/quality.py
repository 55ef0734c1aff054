"""Is a fit a fit? The checks behind FitResult.status, each a number and a limit.

A fitter always returns its best numbers, whether it fitted a face, a wall or a shoulder. These
checks decide what those numbers mean: the share of the face's visible vertices that found the
scan, the robust residual there, whether the face explains the scan better than a smooth
surface would (a wall or a ball is smooth; a face has a nose), coverage, and pose, scale and
coefficients a person can have.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..localise import nose_prominence
from ..pose import Pose

STATUS_OK = "ok"
STATUS_NO_FACE = "no-face"
STATUS_IMPLAUSIBLE = "implausible"


@dataclass(frozen=True)
class QualityLimits:
    """When a fit counts as a face. Set on real Kinect v2 frames (../shared/data/kinect2-faces)
    and on our simulator's faces and non-faces (walls, balls, torsos, rooms); see BENCHMARKS.md.

    inlier_mm : a visible inner-face vertex within this of the scan's surface is an inlier
    min_inlier_share : of the visible inner-face vertices with scan depth under them and not
        hidden by an occluder
    min_partner_share : of the visible inner-face vertices, those with scan depth under them
    max_occluded_share : of the visible inner-face vertices, those with the scan more than
        inlier_mm in front of them (hair, a hand, or a face larger than the model can be)
    max_robust_residual_mm : 1.4826 x the median absolute point-to-plane residual of the inliers
    max_first_choice_residual_mm : the same limit for the localiser's best frontal hypothesis,
        the first fit of a frame (`assess(first_choice=True)`); later hypotheses and the profile
        pass are fallbacks on a frame whose best placement failed, and keep the tighter one
    max_face_to_smooth : the face's RMS residual over the smooth surface's (a quadric fitted to
        the same scan points); a face explains its nose, a quadric does not
    min_nose_prominence_mm, nose_radius_mm : a nose-tip candidate of the scan this prominent
        must lie this close to the fitted nose tip
    max_residual_behind_occluders_mm : when none does, a fit with a robust residual at most this
        (grown with the range) looks again, without the scan in front of the fitted face (a
        hand beside the nose, a fringe, glasses)
    max_unoccluded_nose_distance_mm : the nose found by that second look must lie this close
    """

    inlier_mm: float = 5.0
    # On the 108 real frames of the benchmark (every 3rd), ICT: the 3 fits > 20 mm off had inlier
    # shares 0.65-0.74, face/smooth 0.58-1.02, robust residuals 2.2-2.5 mm; the 104 others
    # 0.53-0.99 (median 0.85), 0.22-0.72 (median 0.34), 1.1-2.6 mm (median 1.6). These limits
    # pass every fit within 10 mm of the labelled nose and none beyond 20 mm (face/smooth alone
    # rejects the three). Session 6 tried 3.0 mm: three real fits 1-7 mm from the labelled
    # nose failed on 2.6-2.9 mm alone, but with the full ICT model a fit 92 mm off then passed
    # at 2.83 mm (face/smooth 0.51). Session 13 split the limit (below).
    min_inlier_share: float = 0.6
    min_partner_share: float = 0.3
    # Session 18: a real crop back-projected 1.46x too large (wrong intrinsics) fitted "ok" with
    # 51 % of the face behind the scan and every other check passed: the part left over fitted
    # well. On the 319 ok fits of kinect2-faces the share is 0.003-0.40 (median 0.15: hair and the
    # Kinect v2's mixed returns at the face's edge), on 154 ok hard simulated fits 0-0.46 (one
    # above 0.40: a hand over the nose, 2.3 mm RMSE).
    max_occluded_share: float = 0.45
    max_robust_residual_mm: float = 2.5
    # Session 13: with today's other checks, 3.0 mm for every fit passed 3 more real fits
    # within 10 mm of the labelled nose (2.6-2.9 mm: noisier frames and open mouths), and, with
    # the full ICT model, again the fit 92 mm off above: a third hypothesis, tried after the best
    # one had failed. So the first choice gets 3.0 mm and the fallbacks keep 2.5 mm.
    max_first_choice_residual_mm: float = 3.0
    max_face_to_smooth: float = 0.55
    min_icp_fitness: float = 0.4
    min_coverage: float = 0.5
    scale_range: tuple = (0.85, 1.15)
    max_tilt_deg: float = 50.0      # pitch and roll
    max_yaw_deg: float = 80.0
    min_nose_prominence_mm: float = 12.0
    nose_radius_mm: float = 15.0
    max_residual_behind_occluders_mm: float = 1.5
    max_unoccluded_nose_distance_mm: float = 10.0
    max_abs_coefficient: float = 10.0  # real faces beyond a 20-identity ICT subset reach 6-9 (kinect2-faces)


def enrolment_refusal(result, limits: QualityLimits = QualityLimits()) -> str | None:
    """Why an ok fit is too noisy to enrol, or None (also for a fit that is not ok: its own
    reasons say more). An enrolled frame stands for its person in every later answer, so
    enrolment takes only fits within the fallbacks' residual limit (`max_robust_residual_mm`,
    grown with the range): a first choice passed between that and
    `max_first_choice_residual_mm` is identified, not enrolled. Session 13 measured why: one
    open-mouthed real frame at 2.75 mm enrolled among its person's five cost rank-1 3.5 points
    and DIR at 5 % FPIR 10 (BENCHMARKS.md)."""
    residual = result.checks.get("robust_residual_mm")
    limit = limits.max_robust_residual_mm * float(result.checks.get("noise_factor") or 1.0)
    if result.ok and residual is not None and residual > limit:
        return (f"the fit is ok but too noisy to enrol (robust residual {residual:.2f} mm, "
                f"enrolment takes at most {limit:.2f} mm at this range): enrol a calm, "
                f"neutral frame; this one can be identified")
    return None


def enrollable(result) -> bool:
    """An ok fit clean enough to enrol (`enrolment_refusal`)."""
    return result.ok and enrolment_refusal(result) is None


PROFILE_YAW_DEG = 40.0  # the nose check measures along the face's own axis from here on
REFERENCE_DEPTH_MM = 900.0  # the limits above hold as they are up to here (the real frames' range)


def noise_factor(z_mm: float) -> float:
    """How much noisier a Kinect v1 is at z_mm than at REFERENCE_DEPTH_MM (>= 1): axial noise
    (Nguyen et al. 2012) and the disparity step's uniform error, both growing with z^2. Kinect v2
    is less noisy far away, so the factor is an upper bound for it."""
    from ..synth import BASELINE_MM, DISPARITY_FOCAL_PX, DISPARITY_STEP_PX, axial_noise_mm

    def sigma(z):
        step = z * z * DISPARITY_STEP_PX / (DISPARITY_FOCAL_PX * BASELINE_MM)
        return float(axial_noise_mm(z)) + step / np.sqrt(12.0)

    return float(max(1.0, sigma(z_mm) / sigma(REFERENCE_DEPTH_MM)))


def _inner_face_residuals(problem, pose: Pose, alpha, beta):
    """Point-to-plane residuals (m,) of the visible, facing inner-face vertices that have a scan
    partner, the partner points (m, 3), and the count of visible vertices."""
    from ..render import depth_along_rays

    x, scene = problem.posed_scene(pose, alpha, beta)
    normals = problem.vertex_normals(x)
    inner = problem.model.regions["inner_face"][problem.crop]
    facing = inner & (np.sum(normals * x, axis=1) < 0)
    hit = depth_along_rays(scene, x / x[:, 2:3])
    visible = facing & (hit >= x[:, 2] - 2.0)
    ok, p, n = problem.surface.lookup(x[visible])
    r = np.sum(n * (x[visible] - p), axis=1)
    return r[ok], p[ok], int(visible.sum())


def _unoccluded_scan(problem, pose: Pose, alpha, beta, margin_mm: float):
    """The problem's scan without its pixels more than margin_mm nearer the camera than the
    rendered fit (a hand, a fringe, glasses), or None when there are none."""
    model_depth = problem.render(pose, alpha, beta if len(beta) else None)
    in_front = np.isfinite(model_depth) & (problem.scan_depth < model_depth - margin_mm)
    if not in_front.any():
        return None
    depth = problem.scan.depth_mm.copy()
    depth[problem.v[in_front], problem.u[in_front]] = 0.0
    return problem.scan.with_depth(depth)


def _smooth_surface_rms(points: np.ndarray) -> float:
    """RMS distance (mm, along z) of points from the quadric z = f(x, y) fitted to them."""
    x, y, z = points.T
    x = x - x.mean()
    y = y - y.mean()
    a = np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=1)
    coef, *_ = np.linalg.lstsq(a, z, rcond=None)
    return float(np.sqrt(np.mean((a @ coef - z) ** 2)))


def assess(problem, pose: Pose, alpha, beta, icp_fitness: float, metrics: dict,
           limits: QualityLimits = QualityLimits(), nose_candidates=None,
           first_choice: bool = False) -> tuple[str, tuple, dict]:
    """(status, reasons, checks) of a fitted pose and shape (finite: the caller checks) on its
    problem's scan, with the metrics `problem.metrics` gave for them (and the scan's
    `localise.face_nose_candidates` in depth, if found already). first_choice: the fit started
    from the localiser's best frontal hypothesis (see `max_first_choice_residual_mm`)."""
    r, points, n_visible = _inner_face_residuals(problem, pose, alpha, beta)
    # Residual limits grow with the sensor's noise beyond REFERENCE_DEPTH_MM (at 1.5 m a Kinect
    # v1 is ~2.3x as noisy as at 0.9 m: a good fit there has residuals a near one would not).
    z_nose = float(pose.apply(problem.model.mean[[problem.model.nose_anchor]])[0, 2])
    factor = noise_factor(z_nose)
    inlier_mm = limits.inlier_mm * factor
    max_residual_mm = (limits.max_first_choice_residual_mm if first_choice
                       else limits.max_robust_residual_mm) * factor
    inliers = np.abs(r) <= inlier_mm  # r: the vertices with a scan partner only
    # Scan points well in front of the face are occluders (hair, a hand, glasses): they neither
    # confirm nor refute it; nor do holes (a Kinect v1's projector shadow beside a turned face
    # takes a third of it), which only count in partner_share.
    occluded = r < -inlier_mm
    judged = max(len(r) - int(occluded.sum()), 1)
    checks = {"icp_fitness": float(icp_fitness), "visible_vertices": n_visible,
              "noise_factor": factor,
              "partner_share": float(len(r) / max(n_visible, 1)),
              "occluded_share": float(occluded.sum() / max(n_visible, 1)),
              "inlier_share": float(inliers.sum() / judged)}
    reasons = []
    if inliers.sum() >= 20:
        ri = r[inliers]
        checks["robust_residual_mm"] = float(1.4826 * np.median(np.abs(ri)))
        face_rms = float(np.sqrt(np.mean(ri ** 2)))
        smooth_rms = _smooth_surface_rms(points[inliers])
        checks["face_rms_mm"], checks["smooth_rms_mm"] = face_rms, smooth_rms
        checks["face_to_smooth"] = face_rms / max(smooth_rms, 1e-6)
    else:
        checks["robust_residual_mm"] = None
        checks["face_to_smooth"] = None
        reasons.append("fewer than 20 of the face's vertices found the scan")
    checks["coverage"] = metrics["coverage"]
    rx, ry, rz = pose.rotation_deg
    checks["rotation_deg"] = [rx, ry, rz]
    checks["scale"] = pose.scale
    checks["max_abs_coefficient"] = float(np.max(np.abs(alpha))) if len(alpha) else 0.0

    if checks["partner_share"] < limits.min_partner_share:
        reasons.append(f"only {100 * checks['partner_share']:.0f} % of the face's visible vertices "
                       f"have scan depth under them (>= {100 * limits.min_partner_share:.0f} % needed)")
    if checks["occluded_share"] > limits.max_occluded_share:
        reasons.append(f"{100 * checks['occluded_share']:.0f} % of the face's visible vertices lie "
                       f"behind the scan by more than {inlier_mm:.1f} mm (at most "
                       f"{100 * limits.max_occluded_share:.0f} %): too little of the face confirms "
                       "it (hair or a hand, or the scan larger than a face: its intrinsics?)")
    if checks["inlier_share"] < limits.min_inlier_share:
        reasons.append(f"only {100 * checks['inlier_share']:.0f} % of the face's visible, unoccluded "
                       f"vertices lie within {inlier_mm:.1f} mm of the scan "
                       f"(>= {100 * limits.min_inlier_share:.0f} % needed)")
    if checks["robust_residual_mm"] is not None and checks["robust_residual_mm"] > max_residual_mm:
        reasons.append(f"robust residual {checks['robust_residual_mm']:.1f} mm "
                       f"(at most {max_residual_mm:.1f} mm at this range)")
    if checks["face_to_smooth"] is not None and checks["face_to_smooth"] > limits.max_face_to_smooth:
        reasons.append(f"a smooth surface explains the scan about as well as the face "
                       f"(residual ratio {checks['face_to_smooth']:.2f}, a face <= "
                       f"{limits.max_face_to_smooth:g}): no nose, no eye sockets")
    if icp_fitness < limits.min_icp_fitness:
        reasons.append(f"ICP fitness {icp_fitness:.2f} (at least {limits.min_icp_fitness:g})")
    if checks["coverage"] < limits.min_coverage:
        reasons.append(f"the face covers {100 * checks['coverage']:.0f} % of the face region "
                       f"(at least {100 * limits.min_coverage:.0f} %)")
    if max(abs(rx), abs(rz)) > limits.max_tilt_deg or abs(ry) > limits.max_yaw_deg:
        reasons.append(f"implausible head rotation ({rx:+.0f}, {ry:+.0f}, {rz:+.0f}) deg")
    if not limits.scale_range[0] <= pose.scale <= limits.scale_range[1]:
        reasons.append(f"implausible scale {pose.scale:.2f}")
    # A face fitted to a forehead under hair, or to a chin, can pass every residual check in its
    # own region; its nose then lies where the scan has none (real frames: every fit within 10 mm
    # of the labelled nose had a candidate of >= 15.9 mm prominence within 15 mm).
    model = problem.model
    nose = pose.apply(model.instance(alpha, beta if len(beta) else None,
                                     vertices=[model.nose_anchor]))[0]
    # Measured in depth; for a face turned further than PROFILE_YAW_DEG along its own axis (its
    # near cheek is nearer the camera than its nose). Along the face's axis at every yaw, or the
    # better of the two, two real fits 80-140 mm off passed (kinect2-faces, yaw 27-34 deg).
    turned = abs(ry) >= PROFILE_YAW_DEG
    axis = pose.rotation[:, 2] if turned else None
    checks["nose_prominence_mm"] = nose_prominence(problem.scan, nose, limits.nose_radius_mm, axis,
                                                   candidates=None if turned else nose_candidates)
    checks["nose_behind_occluders"] = False
    looked_behind = False
    if checks["nose_prominence_mm"] < limits.min_nose_prominence_mm:
        # A hand beside the nose, a fringe or glasses are nearer than it and part of its
        # surroundings: measured with them, a nose under a hand stands out by nothing. What is
        # an occluder is the fit's own say, so this second look is for tight fits only, and the
        # nose it finds must lie within 10 mm of the fitted one, not 15: without the residual
        # limit 7 fits of real faces by the procedural model, 16-100 mm off, passed (residuals
        # 1.8-2.2 mm, the real face taken for an occluder in front of a face fitted behind it);
        # at 15 mm a face fitted 19 mm off under a fringe passed (docs/architecture.md, session 22).
        residual = checks["robust_residual_mm"]
        unoccluded = (None if residual is None
                      or residual > limits.max_residual_behind_occluders_mm * factor
                      else _unoccluded_scan(problem, pose, alpha, beta, inlier_mm))
        if unoccluded is not None:
            looked_behind = True
            behind = nose_prominence(unoccluded, nose, limits.max_unoccluded_nose_distance_mm, axis)
            if behind >= limits.min_nose_prominence_mm:
                checks["nose_prominence_mm"] = behind
                checks["nose_behind_occluders"] = True
    if checks["nose_prominence_mm"] < limits.min_nose_prominence_mm:
        reasons.append(f"no nose in the scan where the fit put one (prominence "
                       f"{checks['nose_prominence_mm']:.0f} mm within {limits.nose_radius_mm:g} mm, "
                       f"a nose >= {limits.min_nose_prominence_mm:g} mm"
                       + (f"; nor within {limits.max_unoccluded_nose_distance_mm:g} mm without what "
                          "lies in front of the face" if looked_behind else "") + ")")
    if checks["max_abs_coefficient"] > limits.max_abs_coefficient:
        reasons.append(f"a shape coefficient reached {checks['max_abs_coefficient']:.1f} sigma")
    return (STATUS_OK if not reasons else STATUS_IMPLAUSIBLE), tuple(reasons), checks

