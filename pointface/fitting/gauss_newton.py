"""Dense Gauss-Newton (Levenberg-Marquardt) fitting of pose, shape and expression at once.

Every crop vertex (or a sub-sample, coarse to fine) is projected into the scan (projective data
association through the intrinsics) and pulled onto the scan's tangent plane there (point-to-
plane, plus a weak point-to-point term). The model is linear in its coefficients, so their
Jacobian is the basis itself; the pose is updated by a small rotation on SO(3), a translation and
a relative scale. A Huber loss with its scale from the residuals' MAD and correspondence rejection
(distance, normal angle, back-facing or hidden vertices) keep hair, holes and the neck out; a
Tikhonov prior on the coefficients (they are in sigmas) keeps every component usable.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter

from ..camera import backproject
from ..mesh import vertex_normals
from ..pose import MODEL_TO_CAMERA, Pose
from ..render import depth_along_rays
from .problem import FitProblem


@dataclass(frozen=True)
class GaussNewtonSchedule:
    """Coarse-to-fine levels: (vertex stride, rejection distance mm, iterations)."""

    levels: tuple = ((4, 15.0, 8), (2, 8.0, 6), (1, 5.0, 6))
    noise_mm: float = 1.5          # the sensor's noise: the unit in which residuals are weighed
    point_to_point_weight: float = 0.1
    max_normal_angle_deg: float = 60.0
    huber_k: float = 1.345
    scale_sigma: float = 0.005     # prior on the scale: sensor and model are metric, size is shape
    landmark_vertex_weight: float = 50.0  # one reference point counts as this many vertices


def _skew_rotation(w: np.ndarray) -> np.ndarray:
    """Rodrigues: the rotation exp([w]x)."""
    theta = np.linalg.norm(w)
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * kx @ kx


class _ScanSurface:
    """Back-projected scan points and normals (from a lightly smoothed depth) per pixel."""

    def __init__(self, problem: FitProblem):
        depth = problem.scan.depth_mm
        valid = depth > 0
        h, w = depth.shape
        v, u = np.indices((h, w))
        k = problem.scan.intrinsics
        # Normalised convolution ignores holes; the normals then see ~2 px of smoothing only.
        weight = gaussian_filter(valid.astype(float), 1.5)
        smooth = gaussian_filter(np.where(valid, depth, 0.0), 1.5) / np.maximum(weight, 1e-6)
        p = backproject(k, u, v, smooth)
        du = np.zeros_like(p)
        dv = np.zeros_like(p)
        du[:, 1:-1] = p[:, 2:] - p[:, :-2]
        dv[1:-1] = p[2:] - p[:-2]
        n = np.cross(du, dv)
        n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
        n *= -np.sign(np.sum(n * p, axis=-1, keepdims=True))  # toward the camera
        near = np.ones_like(valid)
        near[:, 1:-1] &= valid[:, 2:] & valid[:, :-2]
        near[1:-1] &= valid[2:] & valid[:-2]
        near[[0, -1], :] = False
        near[:, [0, -1]] = False
        self.normals = n
        self.depth = depth
        # A pixel is usable where its neighbours are valid and no depth edge runs through it.
        jump = np.zeros_like(valid)
        jump[:, 1:-1] |= np.abs(depth[:, 2:] - depth[:, :-2]) > 15.0
        jump[1:-1] |= np.abs(depth[2:] - depth[:-2]) > 15.0
        self.valid = valid & near & ~jump
        self.intrinsics = k
        self.shape = (h, w)

    def lookup(self, x: np.ndarray):
        """Correspondences of camera points x (m, 3) on their own camera rays: the scan's depth
        and normal interpolated bilinearly at the sub-pixel projection. Returns (ok, points,
        normals); a point whose four neighbouring pixels are not all valid has no partner."""
        k = self.intrinsics
        z = np.maximum(x[:, 2], 1e-6)
        u = k.fx * x[:, 0] / z + k.cx
        v = k.fy * x[:, 1] / z + k.cy
        h, w = self.shape
        inside = (x[:, 2] > 0) & (u >= 0) & (u < w - 1) & (v >= 0) & (v < h - 1)
        u0 = np.where(inside, np.floor(u), 0).astype(int)
        v0 = np.where(inside, np.floor(v), 0).astype(int)
        fu, fv = (u - u0)[:, None], (v - v0)[:, None]
        ok = inside.copy()
        depth = np.zeros(len(x))
        normal = np.zeros((len(x), 3))
        for du, dv, wt in ((0, 0, (1 - fu) * (1 - fv)), (1, 0, fu * (1 - fv)),
                           (0, 1, (1 - fu) * fv), (1, 1, fu * fv)):
            ok &= self.valid[v0 + dv, u0 + du]
            depth += wt[:, 0] * self.depth[v0 + dv, u0 + du]
            normal += wt * self.normals[v0 + dv, u0 + du]
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        points = x / z[:, None] * depth[:, None]
        return ok, points, normal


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
    surface = _ScanSurface(problem)
    state = _State(start.rotation, np.asarray(start.translation_mm, float), start.scale,
                   np.zeros(k), np.zeros(e))
    blocks = problem.shape_block if not e else np.concatenate(
        [problem.shape_block, problem.expression_block], axis=2)
    prior = np.concatenate([np.zeros(6), [1.0 / schedule.scale_sigma ** 2],
                            np.full(k + e, float(opts.prior_weight))])
    cos_max = np.cos(np.radians(schedule.max_normal_angle_deg))
    iterations = 0
    total = sum(it for _, _, it in schedule.levels)
    info = {"iterations": 0, "levels": []}
    for stride, max_dist, n_iter in schedule.levels:
        subset = np.arange(0, len(problem.crop), stride)
        mu = 1e-3
        visible = None
        for _ in range(n_iter):
            x_all = _posed(problem, state, blocks)
            if visible is None or iterations % 2 == 0:
                visible = _visible(problem, x_all)
            system = _linearise(problem, state, blocks, x_all, subset, visible, surface, max_dist,
                                cos_max, schedule)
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
                trial_cost = _cost(problem, trial, blocks, corr, schedule, scale, prior)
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
        info["levels"].append({"stride": stride, "vertices_used": int(n_used) if system else 0,
                               "robust_scale_mm": float(scale) if system else None})
    info["iterations"] = iterations
    return state.pose(), state.alpha, state.beta, info


def _minus_skew(q: np.ndarray) -> np.ndarray:
    """-[q]x for each row of q (m, 3): the derivative of (w x q) with respect to w, (m, 3, 3)."""
    out = np.zeros((len(q), 3, 3))
    out[:, 0, 1], out[:, 0, 2], out[:, 1, 2] = q[:, 2], -q[:, 1], q[:, 0]
    out[:, 1, 0], out[:, 2, 0], out[:, 2, 1] = -q[:, 2], q[:, 1], -q[:, 0]
    return out


def _posed(problem, state, blocks):
    y = problem.mean + blocks @ np.concatenate([state.alpha, state.beta])
    return state.s * y @ (state.rotation @ MODEL_TO_CAMERA).T + state.t


def _visible(problem, x_all):
    """Vertices that face the camera and are not hidden behind the model itself."""
    n = vertex_normals(x_all, problem.triangles)
    facing = np.sum(n * x_all, axis=1) < 0
    hit = depth_along_rays(x_all, problem.triangles, x_all / x_all[:, 2:3])
    return facing & (hit >= x_all[:, 2] - 2.0)


def _residuals(problem, state, blocks, subset, visible, surface, max_dist, cos_max, x_all=None):
    x_all = _posed(problem, state, blocks) if x_all is None else x_all
    x = x_all[subset]
    ok, p, n = surface.lookup(x)
    ok &= visible[subset]
    d = x - p
    ok &= np.linalg.norm(d, axis=1) < max_dist
    model_n = vertex_normals(x_all, problem.triangles)[subset]
    ok &= np.sum(model_n * n, axis=1) > cos_max
    r = np.sum(n * d, axis=1)
    return ok, x, p, n, d, r


def _huber_weights(r, scale, k):
    a = np.abs(r)
    c = k * scale
    return np.where(a <= c, 1.0, c / np.maximum(a, 1e-12))


def _huber(r, scale, k):
    a = np.abs(r)
    c = k * scale
    return np.where(a <= c, 0.5 * a * a, c * (a - 0.5 * c))


def _landmark_terms(problem, x_all, schedule):
    if not len(problem.landmark_index):
        return None
    d = x_all[problem.landmark_index] - problem.landmark_targets
    weight = problem.options.landmark_weight * schedule.landmark_vertex_weight
    return d, weight


def _cost(problem, state, blocks, corr, schedule, scale, prior):
    """The robust cost of a trial state on the correspondences of the last linearisation:
    Levenberg-Marquardt accepts a step only if it lowers this; re-association happens next turn."""
    vertices, p, n = corr
    x_all = _posed(problem, state, blocks)
    d = x_all[vertices] - p
    r = np.sum(n * d, axis=1)
    noise2 = schedule.noise_mm ** 2
    data = (_huber(r, scale, schedule.huber_k).sum()
            + 0.5 * schedule.point_to_point_weight ** 2 * np.sum(d ** 2)) / noise2
    lm = _landmark_terms(problem, x_all, schedule)
    if lm is not None:
        data += 0.5 * lm[1] * np.sum(lm[0] ** 2) / noise2
    params = np.concatenate([state.alpha, state.beta])
    return data + 0.5 * (prior[7:] * params ** 2).sum() + 0.5 * prior[6] * (state.s - 1) ** 2


def _linearise(problem, state, blocks, x_all, subset, visible, surface, max_dist, cos_max, schedule):
    ok, x, p, n, d, r = _residuals(problem, state, blocks, subset, visible, surface, max_dist,
                                   cos_max, x_all)
    if ok.sum() < 50:
        return None
    corr = (subset[ok], p[ok], n[ok])
    x, n, d, r = x[ok], n[ok], d[ok], r[ok]
    scale = max(1.4826 * np.median(np.abs(r - np.median(r))), 0.5 * schedule.noise_mm)
    w = _huber_weights(r, scale, schedule.huber_k)
    q = x - state.t
    linear = state.s * state.rotation @ MODEL_TO_CAMERA
    a = blocks[subset[ok]]                       # (m, 3, k+e) model-frame basis rows
    a_cam = np.einsum("ij,mjk->mik", linear, a)  # camera-frame derivative of x wrt coefficients
    m = len(r)
    # Point-to-plane rows: n . dx/dparams.
    j_plane = np.empty((m, 7 + a.shape[2]))
    j_plane[:, :3] = np.cross(q, n)
    j_plane[:, 3:6] = n
    j_plane[:, 6] = np.sum(n * q, axis=1)
    j_plane[:, 7:] = np.einsum("mi,mik->mk", n, a_cam)
    noise2 = schedule.noise_mm ** 2
    jtj = (j_plane * w[:, None]).T @ j_plane / noise2
    jtr = (j_plane * w[:, None]).T @ r / noise2
    # Point-to-point rows, weak: they keep the fit from sliding along flat regions.
    wp = schedule.point_to_point_weight ** 2
    j_pt = np.zeros((m, 3, 7 + a.shape[2]))
    j_pt[:, :, :3] = _minus_skew(q)              # d(w x q)/dw = -[q]x
    j_pt[:, :, 3:6] = np.eye(3)
    j_pt[:, :, 6] = q
    j_pt[:, :, 7:] = a_cam
    jw = j_pt * w[:, None, None]
    jtj += wp * np.einsum("mip,miq->pq", jw, j_pt) / noise2
    jtr += wp * np.einsum("mip,mi->p", jw, d) / noise2
    cost = (_huber(r, scale, schedule.huber_k).sum() + 0.5 * wp * np.sum(d ** 2)) / noise2
    lm = _landmark_terms(problem, x_all, schedule)
    if lm is not None:
        dl, weight = lm
        idx = problem.landmark_index
        ql = x_all[idx] - state.t
        jl = np.zeros((len(idx), 3, 7 + a.shape[2]))
        jl[:, :, :3] = _minus_skew(ql)
        jl[:, :, 3:6] = np.eye(3)
        jl[:, :, 6] = ql
        jl[:, :, 7:] = np.einsum("ij,mjk->mik", linear, blocks[idx])
        jtj += weight * np.einsum("mip,miq->pq", jl, jl) / noise2
        jtr += weight * np.einsum("mip,mi->p", jl, dl) / noise2
        cost += 0.5 * weight * np.sum(dl ** 2) / noise2
    return jtj, jtr, cost, m, scale, corr
