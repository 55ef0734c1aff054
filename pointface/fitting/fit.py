"""fit(): from a prepared depth map and a model to a FitResult, by any of the methods."""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from ..depth import DepthMap
from ..errors import InputError
from ..localise import LocaliseOptions, face_nose_candidates, localise, nose_near
from ..models import MorphableModel
from ..models.base import NOSE_ANCHOR
from ..models.conform import check_fittable
from ..open3d_module import open3d
from ..pose import Pose
from .icp import coarse_align
from .problem import FitProblem
from .quality import STATUS_IMPLAUSIBLE, STATUS_NO_FACE, STATUS_OK, assess
from .result import FitOptions, FitResult

RETRY_SCORE_MARGIN = 0.1  # later hypotheses are fitted only this close to the best one's score
NOSE_CUE_WEIGHT = 0.1  # of the scan's nose candidate as a reference point (see fit_scan)


def fit(depth: DepthMap, model: MorphableModel, options: FitOptions = FitOptions(), *,
        range_mm: float | None = None, localise_options: LocaliseOptions = LocaliseOptions(),
        progress=None) -> FitResult:
    """Find the face on `depth` (a whole frame, a crop or a band; see `depth.preprocess`) and fit
    `model` to it.

    range_mm : depth range for the relative error delta_r (a fixed band's far - near); None:
        the face region's own depth span
    progress : optional callable(stage: str, steps_done: int, stage_total: int)
    Returns a FitResult whatever happened on the scan: check `result.ok` (or call
    `raise_for_status()`); raises ModelError first for a model no face can be fitted with
    (`models.conform.check_fittable`: a face's size in no unit, components that move nothing);
    `status` is "ok", "no-face" (nothing verified as a face: no pose, no coefficients) or
    "implausible" (fitted, but failing a check in `quality.py`), with `reasons`.
    `timings["fit_s"]` is localisation and fit, without loading or output.
    """
    return fit_scan(depth, model, options, range_mm=range_mm, localise_options=localise_options,
                    progress=progress)[0]


def fit_scan(depth: DepthMap, model: MorphableModel, options: FitOptions = FitOptions(), *,
             range_mm: float | None = None, localise_options: LocaliseOptions = LocaliseOptions(),
             progress=None) -> tuple[FitResult, DepthMap | None]:
    """`fit`, also returning the face region it fitted (None when no face was found)."""
    options = options.resolved()  # the one default and check, shared with the CLI
    check_fittable(model)
    if options.expression is None:
        options = replace(options, expression=bool(model.n_expressions)
                          and options.method == "gauss-newton")
    if options.expression and model.n_expressions == 0:
        raise InputError(f"{model.source}: this model has no expression components")
    if options.method != "gauss-newton" and options.expression:
        raise InputError("--expression needs --method gauss-newton")
    open3d()  # imported before the clock starts: fit_s is the fit alone

    start = time.perf_counter()
    attempts, frontal = [], None
    # Faces turned 45-60 degrees are looked for only when no frontal hypothesis fits (see
    # `localise`'s `profiles`), and only the best of them is fitted (on the hard simulation
    # the second and third never fitted, at 0.06 s each).
    for profiles in (False, True)[:2 if localise_options.profile_yaws_deg else 1]:
        found = localise(depth, model, localise_options, max_faces=1 if profiles else 3,
                         profiles=profiles)
        frontal = frontal if frontal is not None else found
        located_s = time.perf_counter() - start
        common = dict(method=options.method, model_name=model.name, model_path=model.source,
                      model_fingerprint=model.fingerprint, scan=depth.source,
                      camera=depth.intrinsics.to_dict(), localisation=found.to_dict())
        fitted = _fit_faces(found, model, options, range_mm, progress, common, start, located_s,
                            fallback=profiles)
        if profiles:
            # A second chance only: when it fails too, the frontal pass's verdict stands. What
            # it fits at any yaw counts: its candidates are another look at the frame, and on
            # real crops it found 5 frontal noses the frontal pass had ranked too low or
            # failed to fit (4 within 10 mm, one 16 mm; session 14). Until then its faces
            # turned less than 40 deg were refused: with the checks of session 6 such fits had
            # been 80 mm off.
            fitted = [(r, f) for r, f in fitted if r.ok]
        attempts += fitted
        if any(r.ok for r, _ in attempts):
            break
    if not attempts:  # no pose either: the best unverified guess stays in `localisation`
        return FitResult(shape_coefficients=(), expression_coefficients=(), pose=Pose(), metrics={},
                         initial_metrics={}, timings={"fit_s": located_s, "localise_s": located_s},
                         status=STATUS_NO_FACE, reasons=frontal.reasons,
                         **{**common, "localisation": frontal.to_dict()}), None
    result, face = next(((r, f) for r, f in attempts if r.ok), attempts[0])
    if len(attempts) > 1:
        result = replace(result, convergence={**result.convergence, "face_hypotheses_fitted": len(attempts)},
                         timings={**result.timings, "fit_s": time.perf_counter() - start})
    return result, face


def _fit_faces(found, model, options, range_mm, progress, common, start, located_s,
               fallback=False) -> list:
    """Fit the verified faces of one localisation in turn, best first, until one is ok: a hand
    or a chair back can outscore a face in the quick alignment, the full fit's checks cannot be
    fooled as easily. Every face but the first, and all of a `fallback` localisation's (the
    profile pass), is judged as a fallback (`assess`'s first_choice). Returns [(FitResult, face
    region)]."""
    attempts = []
    for i, (hypothesis, face) in enumerate(found.faces):
        if hypothesis.score < found.faces[0][0].score - RETRY_SCORE_MARGIN:
            break  # far behind the best: more likely a head's top or a chair than a face
        where = {**common["localisation"], "best": hypothesis.to_dict(), "face_hypothesis": i,
                 "face_region_px": [*map(int, face.offset), face.shape[1], face.shape[0]]}
        # The scan's nose next to the aligned mean face's as a soft reference point: without
        # it a 20-component face slides 10-20 mm along a real face on about 1 frame in 7.
        # Sessions 7 and 20 tried wider cues (a second fit cued at the hypothesis's start
        # candidate; candidates 25 mm across the line of sight): real crops with open mouths
        # gained, but each let a wrong hard simulated face pass (docs/architecture.md).
        cue, candidates = None, None
        anchor = NOSE_ANCHOR if NOSE_ANCHOR in model.landmarks else "nose_tip"
        if options.landmarks_px is None and anchor in model.landmarks:
            candidates = face_nose_candidates(face)  # the nose check asks for them again
            near = nose_near(face, hypothesis.pose.apply(model.mean[[model.nose_anchor]])[0],
                             candidates=candidates)
            cue = near[1] if near is not None else None
        cued = cue is not None
        attempt = (replace(options, landmarks_px={anchor: cue},
                           landmark_weight=NOSE_CUE_WEIGHT) if cued else options)
        result = _fit_face(face, model, attempt, hypothesis.pose, range_mm, progress,
                           {**common, "localisation": where}, start, located_s, nose_cue=cued,
                           nose_candidates=candidates, first_choice=i == 0 and not fallback)
        attempts.append((result, face))
        if result.ok:
            break
    return attempts


def _fit_face(face, model, options, pose_start, range_mm, progress, common, start, located_s,
              nose_cue=False, nose_candidates=None, first_choice=False):
    """ICP from the hypothesis, then the method, then the checks: one FitResult. With nose_cue
    the only reference point is the scan's nose candidate: its distance goes to the checks,
    not to the metrics (which report the user's reference points). nose_candidates: the face
    region's `face_nose_candidates`, if found already."""
    if range_mm is None:
        valid = face.depth_mm[face.valid]
        range_mm = float(max(valid.max() - valid.min(), 1.0))
    problem = FitProblem(face, model, options, range_mm)
    pose0, icp_info = coarse_align(problem, pose_start)
    alpha0 = np.zeros(problem.components)
    initial = problem.metrics(pose0, alpha0)
    if options.method == "gauss-newton":
        from .gauss_newton import gauss_newton_fit

        pose, alpha, beta, info = gauss_newton_fit(problem, pose0, progress=progress)
        before = info.pop("fit_before_level", None)
        convergence = {**icp_info, **info}
    else:
        from .search import search_fit

        pose, alpha, evaluations = search_fit(problem, pose0, options.method, progress=progress)
        beta, before = np.zeros(0), None
        convergence = {**icp_info, "evaluations": int(sum(evaluations)),
                       "evaluations_per_phase": evaluations, "phases": list(options.phases)}
    if not _finite(pose, alpha, beta):  # nothing to render or check: a failed fit as it is
        return FitResult(shape_coefficients=(), expression_coefficients=(), pose=Pose(), metrics={},
                         initial_metrics=initial, timings={"fit_s": time.perf_counter() - start,
                                                           "localise_s": located_s},
                         convergence=convergence, status=STATUS_IMPLAUSIBLE,
                         reasons=("the fit produced NaN or infinite values",), **common)
    metrics = problem.metrics(pose, alpha, beta)
    status, reasons, checks = assess(problem, pose, alpha, beta, icp_info["icp_fitness"], metrics,
                                     nose_candidates=nose_candidates, first_choice=first_choice)
    if status == STATUS_OK:
        # A face turned beyond 40 deg: the last level fits identity from the face above the mouth,
        # one side of it there. The fit before that level came out nearer the truth (hard
        # simulation, ICT faces turned 45-60 deg: median shape RMSE 1.37 -> 0.85 mm), and is
        # reported when the final fit passes the checks too: judged on its own (the level
        # skipped), a frontal head outside the model's span, fitted 42 deg turned, passed 61 mm
        # off (session 21, docs/architecture.md).
        kept = _passing_fit(problem, before, icp_info["icp_fitness"], nose_candidates, first_choice)
        if kept is not None:
            pose, alpha, beta, metrics, checks = kept
            convergence["fit_before_last_level"] = True
    surface, surface_version = (), 0
    if status == STATUS_OK:  # what recognition compares (identity_surface.py); only of a face
        from .identity_surface import SURFACE_VERSION, identity_surface

        surface = tuple(float(h) for h in identity_surface(problem.surface, model, pose, alpha, beta))
        surface_version = SURFACE_VERSION
    if nose_cue:
        checks["nose_cue_distance_mm"] = metrics.pop("landmark_error_mm", None)
        initial.pop("landmark_error_mm", None)
    return FitResult(
        shape_coefficients=tuple(float(a) for a in alpha),
        expression_coefficients=tuple(float(b) for b in beta),
        pose=pose, metrics=metrics, initial_metrics=initial,
        timings={"fit_s": time.perf_counter() - start, "localise_s": located_s},
        convergence=convergence, status=status, reasons=reasons, checks=checks,
        identity_surface=surface, identity_surface_version=surface_version, **common)


def _passing_fit(problem, fit, icp_fitness, nose_candidates, first_choice):
    """(pose, alpha, beta, metrics, checks) of a fit (pose, alpha, beta) that passes the checks,
    or None (also for None)."""
    if fit is None or not _finite(*fit):
        return None
    metrics = problem.metrics(*fit)
    status, _, checks = assess(problem, *fit, icp_fitness, metrics, nose_candidates=nose_candidates,
                               first_choice=first_choice)
    return (*fit, metrics, checks) if status == STATUS_OK else None


def _finite(pose: Pose, alpha, beta) -> bool:
    """Every pose value and coefficient finite."""
    return bool(np.all(np.isfinite(np.concatenate([[pose.scale], pose.translation_mm,
                                                   pose.rotation_deg, alpha, beta]))))


def fitted_mesh(result: FitResult, model: MorphableModel) -> tuple[np.ndarray, np.ndarray]:
    """The fitted instance in the camera frame (mm): vertices (n, 3) and the model's triangles."""
    shape = model.instance(result.shape_coefficients, result.expression_coefficients or None)
    return result.pose.apply(shape), model.triangles


def fitted_triangle_mesh(result: FitResult, model: MorphableModel):
    """The fitted instance as an Open3D TriangleMesh (camera frame, mm, with vertex normals),
    ready for o3d.visualization.draw_geometries or registration against the scan's cloud."""
    o3d = open3d()

    vertices, triangles = fitted_mesh(result, model)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices),
                                     o3d.utility.Vector3iVector(triangles.astype(np.int32)))
    mesh.compute_vertex_normals()
    return mesh


def fitted_depth(scan: DepthMap, model: MorphableModel, result: FitResult) -> np.ndarray:
    """The fitted instance's crop rendered in the scan's camera: (H, W) mm, NaN where nothing."""
    from ..render import render_depth_image

    problem = FitProblem(scan, model, FitOptions(components=len(result.shape_coefficients),
                                                 expression=bool(result.expression_coefficients)),
                         100.0)
    vertices = problem.posed(result.pose, result.shape_coefficients,
                             result.expression_coefficients or None)
    depth = render_depth_image(vertices, problem.triangles, scan.intrinsics, scan.shape)
    return np.where(depth > 0, depth, np.nan)
