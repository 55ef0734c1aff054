"""The thesis's search: alternating pose and shape phases by a global method and a COBYLA polish.

Pose phases search offsets from the phase's starting pose (rotation and scale about the face's
centroid, so a turn does not swing the face across the image); shape phases search the first N
coefficients within +-bound_sigma. Each phase starts from the last one's result.
"""
from __future__ import annotations

import numpy as np

from ..pose import Pose, rotation_matrix
from .problem import FitProblem

POSE_BOUNDS = np.array([8.0, 8.0, 8.0, 12.0, 12.0, 12.0, 0.05])  # deg, deg, deg, mm, mm, mm, scale
GLOBAL_SHARE = 0.6  # of each phase's budget; the rest polishes with COBYLA


def offset_pose(pose: Pose, offset: np.ndarray, centre: np.ndarray) -> Pose:
    """Apply rotation/translation/scale offsets about `centre` (camera frame, mm)."""
    r = rotation_matrix(*offset[:3])
    ds = 1.0 + offset[6]
    rotation = r @ pose.rotation
    t = ds * r @ (np.asarray(pose.translation_mm) - centre) + centre + offset[3:6]
    return Pose.from_rotation(rotation, t, pose.scale * ds)


class _Counted:
    """Wraps an objective: counts evaluations, keeps the best point, reports progress."""

    def __init__(self, f, budget, progress):
        self.f, self.budget, self.progress = f, budget, progress
        self.n, self.best_x, self.best_f = 0, None, np.inf

    def __call__(self, x, grad=None):
        if self.n >= self.budget:  # scipy's annealing can overrun maxfun slightly
            return self.best_f if np.isfinite(self.best_f) else 1e9
        value = float(self.f(np.asarray(x, float)))
        self.n += 1
        if value < self.best_f:
            self.best_f, self.best_x = value, np.array(x, float)
        if self.progress:
            self.progress(1)
        return value


def minimise(f, lower, upper, x0, method: str, budget: int, seed: int, progress=None):
    """Global search (nlopt CRS2/ISRES/MLSL, or scipy's simulated annealing) then COBYLA."""
    import nlopt

    n = len(x0)
    counted = _Counted(f, budget, progress)
    global_budget = max(int(budget * GLOBAL_SHARE), 2 * n + 2)
    x0 = np.clip(x0, lower, upper)
    counted(x0)
    if method == "anneal":
        from scipy.optimize import dual_annealing

        dual_annealing(lambda x: counted(x), list(zip(lower, upper)), maxfun=global_budget,
                       no_local_search=True, x0=x0, rng=np.random.default_rng(seed))
    else:
        nlopt.srand(int(seed))
        algorithm = {"crs2": nlopt.GN_CRS2_LM, "isres": nlopt.GN_ISRES,
                     "mlsl": nlopt.G_MLSL_LDS}[method]
        opt = nlopt.opt(algorithm, n)
        if method == "mlsl":
            local = nlopt.opt(nlopt.LN_COBYLA, n)
            local.set_maxeval(max(global_budget // 6, n + 2))
            local.set_xtol_rel(1e-3)
            opt.set_local_optimizer(local)
        else:
            opt.set_population(max(2 * (n + 1), 10))
        opt.set_lower_bounds(lower)
        opt.set_upper_bounds(upper)
        opt.set_min_objective(counted)
        opt.set_maxeval(global_budget)
        _run(opt, counted.best_x)
    polish = budget - counted.n
    if polish > n + 1:
        opt = nlopt.opt(nlopt.LN_COBYLA, n)
        opt.set_lower_bounds(lower)
        opt.set_upper_bounds(upper)
        opt.set_min_objective(counted)
        opt.set_maxeval(polish)
        opt.set_initial_step((upper - lower) * 0.05)
        opt.set_xtol_abs(1e-4 * (upper - lower))
        _run(opt, counted.best_x)
    return counted.best_x, counted.best_f, counted.n


def _run(opt, x0):
    import nlopt

    try:
        opt.optimize(np.asarray(x0, float))
    except (nlopt.RoundoffLimited, nlopt.ForcedStop):
        pass  # the counted wrapper still holds the best point found


def search_fit(problem: FitProblem, pose: Pose, method: str, *, progress=None):
    """Run the phase schedule; returns (pose, alpha, evaluations per phase)."""
    options = problem.options
    alpha = np.zeros(problem.components)
    evaluations = []
    for i, phase in enumerate(options.phases):
        budget = int(options.evaluations_per_phase)
        step = (lambda k: progress(phase, k, budget)) if progress else None
        seed = int(options.seed) * 31 + i
        if phase == "pose":
            centre = problem.posed(pose, alpha).mean(axis=0)

            def f(x, pose=pose, centre=centre):
                return problem.objective(offset_pose(pose, x, centre), alpha)

            x, _, n = minimise(f, -POSE_BOUNDS, POSE_BOUNDS, np.zeros(7), method, budget, seed, step)
            pose = offset_pose(pose, x, centre)
        elif phase == "shape":
            b = np.full(problem.components, float(options.bound_sigma))

            def f(x, pose=pose):
                return problem.objective(pose, x)

            alpha, _, n = minimise(f, -b, b, alpha, method, budget, seed, step)
        else:
            raise ValueError(f"unknown phase {phase!r}: use 'pose' or 'shape'")
        evaluations.append(n)
    return pose, alpha, evaluations
