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


# ---- the thesis's recognition protocol (chapter 7) on synthetic people -----------------------

def synthetic_people(model: MorphableModel, people: int, scans: int, *, seed: int = 0,
                     hair_mm: float = 0.0, scan_range=(10, 15)):
    """Yield (person, scan index, depth uint16, truth) for `people` random identities; `scans` per
    person (0: a random number in scan_range, like the thesis's 10-15). Every second scan of a
    person gets `hair_mm` of hair."""
    from .synth import synthesize

    rng = np.random.default_rng(seed)
    for p in range(people):
        identity = np.clip(rng.standard_normal(model.n_components), -3, 3)
        count = scans or int(rng.integers(scan_range[0], scan_range[1] + 1))
        for s in range(count):
            depth, truth = synthesize(model, rng=rng, coefficients=identity,
                                      hair_mm=hair_mm if s % 2 else 0.0)
            yield f"person{p + 1}", s, depth, truth


def fit_people(model, people, scans, fit_options, *, seed=0, hair_mm=0.0, progress=None):
    """Fit every synthetic scan; a DataFrame with person, scan, coefficients, metrics."""
    import pandas as pd

    from .camera import KINECT_V1
    from .depth import DepthMap, check_depth_map, preprocess
    from .fitting import fit

    rows = []
    for person, s, depth, truth in synthetic_people(model, people, scans, seed=seed, hair_mm=hair_mm):
        face = preprocess(DepthMap(check_depth_map(depth, source=f"{person}/{s}"), KINECT_V1))
        result = fit(face, model, fit_options)
        if not result.ok:  # a refused fit has no identity to classify; counted by the caller
            rows.append({"person": person, "scan": s, "status": result.status,
                         "coefficients": None, "delta_r_percent": np.nan, "shape_rmse_mm": np.nan,
                         "fit_s": result.timings["fit_s"]})
            continue
        rows.append({"person": person, "scan": s, "status": result.status,
                     "coefficients": np.array(result.shape_coefficients),
                     "delta_r_percent": result.metrics["relative_error_percent"],
                     "shape_rmse_mm": shape_rmse(model, result.shape_coefficients, truth["shape_coefficients"]),
                     "fit_s": result.timings["fit_s"]})
        if progress:
            progress(1)
    return pd.DataFrame(rows)


def thesis_protocol(fits, *, enrolled_scans: int = 7, classifiers=None, target_frr: float = 0.05):
    """The thesis's split: the first `enrolled_scans` scans of every person but the last are
    enrolled, their other scans are probes, the last person is never enrolled.

    Returns (summary, scores): per classifier the training and test accuracy (closed set), the
    share of known probes and of the unknown person's scans rejected at the threshold
    calibrated (leave-one-out, target_frr) on the enrolled scans, and DIR at a few FPIR; and one
    row per probe and classifier.
    """
    import pandas as pd

    from .recognition import CLASSIFIERS, calibrate_threshold, identify, make_classifier

    names = classifiers or list(CLASSIFIERS)
    people = sorted(fits.person.unique(), key=lambda p: int(p.replace("person", "")) if p.startswith("person") and p[6:].isdigit() else 0)
    unknown = people[-1]
    known = fits.person != unknown
    train = fits[known & (fits.scan < enrolled_scans)]
    probes = fits[known & (fits.scan >= enrolled_scans)]
    impostors = fits[~known]
    X, y = np.stack(train.coefficients), train.person.to_numpy()
    summary, score_rows = [], []
    for name in names:
        clf = make_classifier(name).fit(X, y)
        threshold = calibrate_threshold(name, X, y, target_frr)
        train_acc = float((clf.predict(X) == y).mean())
        result = {"classifier": name, "train_accuracy": train_acc, "threshold": threshold}
        known_matches = identify(clf, np.stack(probes.coefficients), threshold) if len(probes) else []
        unknown_matches = identify(clf, np.stack(impostors.coefficients), threshold) if len(impostors) else []
        correct = np.array([m.best == t for m, t in zip(known_matches, probes.person)])
        known_scores = np.array([m.score for m in known_matches])
        unknown_scores = np.array([m.score for m in unknown_matches])
        result["test_accuracy"] = float(correct.mean()) if len(correct) else float("nan")
        result["known_rejected"] = float(np.mean(known_scores < threshold)) if len(known_scores) else float("nan")
        result["unknown_rejected"] = int(np.sum(unknown_scores < threshold))
        result["unknown_probes"] = int(len(unknown_scores))
        for fpir in (0.0, 0.1, 0.25):
            result[f"dir_at_fpir_{fpir:g}"] = detection_identification_rate(known_scores, correct, unknown_scores, fpir)
        summary.append(result)
        for (truth, match) in list(zip(probes.person, known_matches)) + list(zip(impostors.person, unknown_matches)):
            score_rows.append({"classifier": name, "truth": truth, "enrolled": truth != unknown,
                               "best": match.best, "score": match.score,
                               "accepted": match.person is not None})
    return pd.DataFrame(summary), pd.DataFrame(score_rows)


def detection_identification_rate(known_scores, correct, unknown_scores, fpir: float) -> float:
    """DIR: share of known probes identified correctly with a score above the threshold at which
    at most `fpir` of the unknown probes are (falsely) accepted."""
    if len(known_scores) == 0:
        return float("nan")
    if len(unknown_scores) == 0:
        return float(np.mean(correct))
    ranked = np.sort(unknown_scores)[::-1]
    allowed = int(np.floor(fpir * len(ranked)))
    threshold = ranked[allowed] if allowed < len(ranked) else -np.inf
    return float(np.mean(correct & (known_scores > threshold)))
