"""Dense Gauss-Newton (Levenberg-Marquardt) fitting of pose, shape and expression at once.

Every crop vertex (or a sub-sample, coarse to fine) is projected into the scan (projective data
association through the intrinsics) and pulled onto the scan's tangent plane there (point-to-
plane, plus a weak point-to-point term). The model is linear in its coefficients, so their
Jacobian is the basis itself; the pose is updated by a small rotation on SO(3), a translation and
a relative scale. A Tikhonov prior on the coefficients (they are in sigmas) keeps every component
usable.

Robustness. Hair over the forehead looks to a least-squares fit like a fuller forehead, and a
20-component model can grow one. So the coarse level fits the face below the brows only, with a
loss that lets points far in front of the model go (Tukey's biweight there, Huber behind); the
forehead is then predicted from the rest of the face. From that prediction, scan patches well in
front of the model are taken for occluders (hair, a hand, a beard) and left out, and the fine
level fits every vertex with a symmetric Huber loss (a one-sided loss biases a fit under
symmetric noise). Correspondences are also rejected by distance, normal angle, and for back-
facing or self-hidden vertices; the Huber scale comes from the residuals' MAD.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..pose import MODEL_TO_CAMERA, Pose
from ..render import depth_along_rays, mesh_scene
from .problem import FitProblem


@dataclass(frozen=True)
class Level:
    """One stage of the coarse-to-fine schedule.

    stride : fit every stride-th crop vertex
    max_distance_mm : correspondences further apart than this are rejected
    iterations : at most this many Levenberg-Marquardt steps
    occluder_k : Tukey's c, in robust scales, for scan points in front of the model (0: Huber on
        both sides)
    max_height_mm : only vertices at most this far above the nose tip (on the mean face); None: all
    min_height_mm : only vertices at least this far above the nose tip (negative: below it); None: all
    keep_before_yaw_deg : when the face's |yaw| (about the camera's y) exceeds this as the level
        starts, the fit before the level is returned as well (`info["fit_before_level"]`: pose,
        alpha, beta) for the caller to weigh; None: never (one level at most sets it)
    """

    stride: int
    max_distance_mm: float
    iterations: int
    occluder_k: float = 0.0
    max_height_mm: float | None = None
    min_height_mm: float | None = None
    keep_before_yaw_deg: float | None = None


@dataclass(frozen=True)
class GaussNewtonSchedule:
    """The levels and the constants of the loss. Tuned on synthetic Kinect v1 scans of ICT and
    default-model faces with and without hair (benchmarks/fit_methods.py)."""

    levels: tuple = (Level(4, 15.0, 6, occluder_k=3.0, max_height_mm=35.0),  # below the brows
                     Level(1, 5.0, 5),
                     # Identity again from the face above the mouth only, which expressions
                     # leave alone: real frames (kinect2-faces, expressions changing every frame)
                     # 74 -> 82 % rank-1, no ok fit 20 mm off (was 3); see BENCHMARKS.md.
                     # A face turned beyond 40 deg shows one side above the mouth: the fit before
                     # this level is returned too (fit.py prefers it when both pass the checks).
                     Level(1, 5.0, 4, min_height_mm=-20.0, keep_before_yaw_deg=40.0))
    noise_mm: float = 1.5          # the sensor's noise: the unit in which residuals are weighed
    point_to_point_weight: float = 0.1
    max_normal_angle_deg: float = 60.0
    huber_k: float = 1.345
    occluder_mm: float = 4.0       # scan patches this much in front of the model are occluders
    occluder_grow_px: int = 5      # and so are their borders, where hair thins out
    scale_sigma: float = 0.005     # prior on the scale: sensor and model are metric, size is shape
    visibility_every: int = 4      # iterations between self-occlusion and occluder updates
    landmark_vertex_weight: float = 50.0  # one reference point counts as this many vertices


def _skew_rotation(w: np.ndarray) -> np.ndarray:
    """Rodrigues: the rotation exp([w]x)."""
    theta = np.linalg.norm(w)
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * kx @ kx


class _State:
    def __init__(self, rotation, t, s, alpha, beta):
        self.rotation, self.t, self.s, self.alpha, self.beta = rotation, t, s, alpha, beta

    def updated(self, delta, k, e, expression_bounds):
        w, tau, ds = delta[:3], delta[3:6], delta[6]
        beta = self.beta + delta[7 + k:7 + k + e]
        if e:
            beta = np.clip(beta, *expression_bounds)
        return _State(_skew_rotation(w) @ self.rotation, self.t + tau, self.s * (1.0 + ds),
                      self.alpha + delta[7:7 + k], beta)

    def pose(self) -> Pose:
        return Pose.from_rotation(self.rotation, self.t, self.s)


def gauss_newton_fit(problem: FitProblem, start: Pose, schedule: GaussNewtonSchedule = GaussNewtonSchedule(),
                     progress=None):
    """Returns (pose, alpha, beta, info) starting from the coarse alignment `start`."""
    opts = problem.options
    k, e = problem.components, problem.n_expressions
    model = problem.model
    bounds = (0.0, 1.0) if model.expression_kind == "blendshape" else (-3.0, 3.0)
    surface = problem.surface
    state = _State(start.rotation, np.asarray(start.translation_mm, float), start.scale,
                   np.zeros(k), np.zeros(e))
    blocks = problem.shape_block if not e else np.concatenate(
        [problem.shape_block, problem.expression_block], axis=2)
    prior = np.concatenate([np.zeros(6), [1.0 / schedule.scale_sigma ** 2],
                            np.full(k + e, float(opts.prior_weight))])
    iterations = 0
    total = sum(level.iterations for level in schedule.levels)
    info = {"iterations": 0, "levels": []}
    tip_height = model.mean[model.nose_anchor, 1]
    occluded = np.zeros(surface.shape, bool)
    for level in schedule.levels:
        if level.keep_before_yaw_deg is not None:
            pose = state.pose()
            if abs(pose.rotation_deg[1]) > level.keep_before_yaw_deg:
                info["fit_before_level"] = (pose, state.alpha, state.beta)
        subset = np.arange(0, len(problem.crop), level.stride)
        if level.max_height_mm is not None:
            subset = subset[problem.mean[subset, 1] - tip_height <= level.max_height_mm]
        if level.min_height_mm is not None:
            subset = subset[problem.mean[subset, 1] - tip_height >= level.min_height_mm]
        mu = 1e-3
        system = None
        for step in range(level.iterations):
            x_all = _posed(problem, state, blocks)
            normals = problem.vertex_normals(x_all)
            if step % schedule.visibility_every == 0:
                scene = mesh_scene(x_all, problem.triangles)
                visible = _visible(scene, x_all[subset], normals[subset])
                if schedule.occluder_mm:
                    occluded = _occluders(problem, scene, schedule)
            system = _linearise(problem, state, blocks, x_all, normals, subset, visible, surface,
                                surface.valid & ~occluded, level, schedule)
            if system is None:
                break
            jtj, jtr, cost, n_used, scale, corr = system
            params = np.concatenate([np.zeros(7), state.alpha, state.beta])
            grad = jtr + prior * params
            grad[6] += prior[6] * (state.s - 1.0)
            cost += 0.5 * (prior[7:] * params[7:] ** 2).sum() + 0.5 * prior[6] * (state.s - 1) ** 2
            hessian = jtj + np.diag(prior)
            accepted = False
            for _try in range(6):
                damped = hessian + mu * np.diag(np.diag(hessian) + 1e-9)
                delta = -np.linalg.solve(damped, grad)
                trial = state.updated(delta, k, e, bounds)
                trial_cost = _cost(problem, trial, blocks, corr, level, schedule, scale, prior)
                if trial_cost <= cost:
                    state, accepted = trial, True
                    mu = max(mu / 3.0, 1e-7)
                    break
                mu *= 5.0
            iterations += 1
            if progress:
                progress("gauss-newton", 1, total)
            if not accepted or (np.abs(delta[:3]).max() < 1e-5 and np.abs(delta[3:6]).max() < 1e-3
                                and np.abs(delta[7:]).max() < 1e-3):
                break
        info["levels"].append({"stride": level.stride, "vertices_used": int(n_used) if system else 0,
                               "robust_scale_mm": float(scale) if system else None})
    info["iterations"] = iterations
    info["occluded_pixels"] = int(occluded.sum())
    return state.pose(), state.alpha, state.beta, info


def _minus_skew(q: np.ndarray) -> np.ndarray:
    """-[q]x for each row of q (m, 3): the derivative of (w x q) with respect to w, (m, 3, 3)."""
    out = np.zeros((len(q), 3, 3))
    out[:, 0, 1], out[:, 0, 2], out[:, 1, 2] = q[:, 2], -q[:, 1], q[:, 0]
    out[:, 1, 0], out[:, 2, 0], out[:, 2, 1] = -q[:, 2], q[:, 1], -q[:, 0]
    return out


def _posed(problem, state, blocks, vertices=slice(None)):
    """Camera-frame crop vertices (or the given ones) of a state."""
    y = problem.mean[vertices] + blocks[vertices] @ np.concatenate([state.alpha, state.beta])
    return state.s * y @ (state.rotation @ MODEL_TO_CAMERA).T + state.t


def _visible(scene, x, normals):
    """Which vertices x (with their normals) face the camera and are not hidden behind the model
    (the scene of the posed model)."""
    facing = np.sum(normals * x, axis=1) < 0
    hit = depth_along_rays(scene, x / x[:, 2:3])
    return facing & (hit >= x[:, 2] - 2.0)


def _occluders(problem, scene, schedule):
    """Scan pixels taken for something in front of the face (hair, a hand, a beard): those more
    than occluder_mm nearer than the current model, in patches that survive a 3x3 opening (noise
    does not), grown by occluder_grow_px to take in their thin edges, such as a hairline."""
    from scipy.ndimage import binary_dilation, binary_opening

    model_depth = problem.renderer.render_scene(scene)
    front = np.zeros(problem.scan.shape, bool)
    front[problem.v, problem.u] = model_depth - problem.scan_depth > schedule.occluder_mm
    front = binary_opening(front, np.ones((3, 3), bool))
    if schedule.occluder_grow_px:
        front = binary_dilation(front, iterations=schedule.occluder_grow_px)
    return front


def _residuals(x_all, normals, subset, visible, surface, usable, max_dist, cos_max):
    x = x_all[subset]
    ok, p, n = surface.lookup(x, usable)
    ok &= visible
    d = x - p
    ok &= np.linalg.norm(d, axis=1) < max_dist
    ok &= np.sum(normals[subset] * n, axis=1) > cos_max
    r = np.sum(n * d, axis=1)
    return ok, x, p, n, d, r


def _robust_weights(r, scale, huber_k, occluder_k):
    """IRLS weights of point-to-plane residuals r = n . (model - scan), n the scan's normal
    toward the camera, so r < 0 where the scan lies in front of the model. Huber behind; in
    front, where hair, a hand or a beard can hide the skin, Tukey's biweight (occluder_k > 0),
    which lets far occluders go entirely."""
    a = np.abs(r)
    c = huber_k * scale
    w = np.where(a <= c, 1.0, c / np.maximum(a, 1e-12))
    if occluder_k:
        c_front = occluder_k * scale
        front = r < 0
        w[front] = np.clip(1.0 - (a[front] / c_front) ** 2, 0.0, None) ** 2
    return w


def _robust_cost(r, scale, huber_k, occluder_k):
    """The loss whose IRLS weights `_robust_weights` gives, summed."""
    a = np.abs(r)
    c = huber_k * scale
    rho = np.where(a <= c, 0.5 * a * a, c * (a - 0.5 * c))
    if occluder_k:
        c_front = occluder_k * scale
        front = r < 0
        u = np.minimum(a[front] / c_front, 1.0)
        rho[front] = c_front ** 2 / 6.0 * (1.0 - (1.0 - u * u) ** 3)
    return rho.sum()


def _landmark_terms(problem, state, blocks, schedule):
    if not len(problem.landmark_index):
        return None
    d = _posed(problem, state, blocks, problem.landmark_index) - problem.landmark_targets
    weight = problem.options.landmark_weight * schedule.landmark_vertex_weight
    return d, weight


def _cost(problem, state, blocks, corr, level, schedule, scale, prior):
    """The robust cost of a trial state on the correspondences of the last linearisation:
    Levenberg-Marquardt accepts a step only if it lowers this; re-association happens next turn."""
    vertices, p, n, w = corr
    d = _posed(problem, state, blocks, vertices) - p
    r = np.sum(n * d, axis=1)
    noise2 = schedule.noise_mm ** 2
    data = (_robust_cost(r, scale, schedule.huber_k, level.occluder_k)
            + 0.5 * schedule.point_to_point_weight ** 2 * np.sum(w * np.sum(d ** 2, axis=1))) / noise2
    lm = _landmark_terms(problem, state, blocks, schedule)
    if lm is not None:
        data += 0.5 * lm[1] * np.sum(lm[0] ** 2) / noise2
    params = np.concatenate([state.alpha, state.beta])
    return data + 0.5 * (prior[7:] * params ** 2).sum() + 0.5 * prior[6] * (state.s - 1) ** 2


def _point_jacobian(q, a_cam):
    """d x / d(w, t, ds, coefficients) for camera points x = s R B y + t with q = x - t:
    (m, 3, 7 + k + e). The rotation's block is d(w x q)/dw = -[q]x."""
    j = np.zeros((len(q), 3, 7 + a_cam.shape[2]))
    j[:, :, :3] = _minus_skew(q)
    j[:, :, 3:6] = np.eye(3)
    j[:, :, 6] = q
    j[:, :, 7:] = a_cam
    return j


def _linearise(problem, state, blocks, x_all, normals, subset, visible, surface, usable, level,
               schedule):
    cos_max = np.cos(np.radians(schedule.max_normal_angle_deg))
    ok, x, p, n, d, r = _residuals(x_all, normals, subset, visible, surface, usable,
                                   level.max_distance_mm, cos_max)
    if ok.sum() < 50:
        return None
    x, n, d, r = x[ok], n[ok], d[ok], r[ok]
    scale = max(1.4826 * np.median(np.abs(r - np.median(r))), 0.5 * schedule.noise_mm)
    w = _robust_weights(r, scale, schedule.huber_k, level.occluder_k)
    corr = (subset[ok], p[ok], n, w)
    linear = state.s * state.rotation @ MODEL_TO_CAMERA
    # Camera-frame derivative of each point with respect to everything, (m, 3, P).
    j_pt = _point_jacobian(x - state.t, linear @ blocks[subset[ok]])
    n_params = j_pt.shape[2]
    # Point-to-plane rows are the normal's projection of the point rows.
    j_plane = np.einsum("mi,mip->mp", n, j_pt)
    noise2 = schedule.noise_mm ** 2
    jw = j_plane * w[:, None]
    jtj = jw.T @ j_plane / noise2
    jtr = jw.T @ r / noise2
    # Point-to-point rows, weak: they keep the fit from sliding along flat regions. The same
    # weights as the plane rows, so an occluder rejected there is rejected here.
    wp = schedule.point_to_point_weight ** 2
    jw_pt = (j_pt * w[:, None, None]).reshape(-1, n_params)
    jtj += wp * jw_pt.T @ j_pt.reshape(-1, n_params) / noise2
    jtr += wp * jw_pt.T @ d.ravel() / noise2
    cost = (_robust_cost(r, scale, schedule.huber_k, level.occluder_k)
            + 0.5 * wp * np.sum(w * np.sum(d ** 2, axis=1))) / noise2
    lm = _landmark_terms(problem, state, blocks, schedule)
    if lm is not None:
        dl, weight = lm
        idx = problem.landmark_index
        jl = _point_jacobian(x_all[idx] - state.t, linear @ blocks[idx]).reshape(-1, n_params)
        jtj += weight * jl.T @ jl / noise2
        jtr += weight * jl.T @ dl.ravel() / noise2
        cost += 0.5 * weight * np.sum(dl ** 2) / noise2
    return jtj, jtr, cost, len(r), scale, corr
