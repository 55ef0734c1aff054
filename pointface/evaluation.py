"""Accuracy measures and the experiments behind the benchmarks, as plain numbers and DataFrames."""
from __future__ import annotations

import numpy as np

from .models import MorphableModel


def rigid_align(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """`source` (n, 3) moved by the rotation and translation that best fit it onto `target`
    (Kabsch, no scale, no reflection)."""
    cs, ct = source.mean(axis=0), target.mean(axis=0)
    h = (source - cs).T @ (target - ct)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return (source - cs) @ r.T + ct


def shape_rmse(model: MorphableModel, fitted_alpha, true_alpha, *, region: str = "inner_face",
               fitted_expression=None, true_expression=None) -> float:
    """RMSE (mm) between the fitted and the true shape over a region's vertices, after rigid
    alignment: the shape error with pose taken out."""
    idx = np.flatnonzero(model.regions[region])
    fitted = model.instance(fitted_alpha, fitted_expression, vertices=idx)
    truth = model.instance(true_alpha, true_expression, vertices=idx)
    aligned = rigid_align(fitted, truth)
    return float(np.sqrt(np.mean(np.sum((aligned - truth) ** 2, axis=1))))
