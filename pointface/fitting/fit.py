"""fit(): from a prepared depth map and a model to a FitResult, by any of the methods."""
from __future__ import annotations

import time

import numpy as np

from ..depth import DepthMap
from ..errors import InputError
from ..models import MorphableModel
from .icp import coarse_align
from .problem import FitProblem
from .result import METHODS, FitOptions, FitResult


def fit(scan: DepthMap, model: MorphableModel, options: FitOptions = FitOptions(), *,
        range_mm: float = 100.0, progress=None) -> FitResult:
    """Fit `model` to a pre-processed scan (see `depth.preprocess`).

    range_mm : depth range for the relative error delta_r (the band's far - near)
    progress : optional callable(stage: str, steps_done: int, stage_total: int)
    Returns a FitResult; `timings["fit_s"]` is the fit alone (no loading, no output).
    """
    if options.method not in METHODS:
        raise InputError(f"method {options.method!r}: choose one of {', '.join(METHODS)}")
    if options.components < 0:
        raise InputError(f"components must be >= 0, got {options.components}")
    if options.expression and model.n_expressions == 0:
        raise InputError(f"{model.source}: this model has no expression components")
    if options.method != "gauss-newton" and options.expression:
        raise InputError("--expression needs --method gauss-newton")
    import open3d  # noqa: F401  (imported before the clock starts: fit_s is the fit alone)

    start = time.perf_counter()
    problem = FitProblem(scan, model, options, range_mm)
    pose0, icp_info = coarse_align(problem)
    alpha0 = np.zeros(problem.components)
    initial = problem.metrics(pose0, alpha0)
    if options.method == "gauss-newton":
        from .gauss_newton import gauss_newton_fit

        pose, alpha, beta, info = gauss_newton_fit(problem, pose0, progress=progress)
        convergence = {**icp_info, **info}
    else:
        from .search import search_fit

        pose, alpha, evaluations = search_fit(problem, pose0, options.method, progress=progress)
        beta = np.zeros(0)
        convergence = {**icp_info, "evaluations": int(sum(evaluations)),
                       "evaluations_per_phase": evaluations, "phases": list(options.phases)}
    metrics = problem.metrics(pose, alpha, beta)
    fit_s = time.perf_counter() - start
    return FitResult(
        shape_coefficients=tuple(float(a) for a in alpha),
        expression_coefficients=tuple(float(b) for b in beta),
        pose=pose, metrics=metrics, initial_metrics=initial, method=options.method,
        model_name=model.name, model_path=model.source, model_fingerprint=model.fingerprint,
        timings={"fit_s": fit_s}, convergence=convergence, scan=scan.source)


def fitted_mesh(result: FitResult, model: MorphableModel) -> tuple[np.ndarray, np.ndarray]:
    """The fitted instance in the camera frame (mm): vertices (n, 3) and the model's triangles."""
    shape = model.instance(result.shape_coefficients, result.expression_coefficients or None)
    return result.pose.apply(shape), model.triangles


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
