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


# ---- the thesis's recognition protocol (chapter 7), on real or synthetic people -----------------

def synthetic_people(model: MorphableModel, people: int, scans: int, *, seed: int = 0,
                     hair_mm: float = 0.0, scan_range=(10, 15), hard: bool = False):
    """Yield (person, scan index, depth uint16, truth) for `people` random identities; `scans` per
    person (0: a random number in scan_range, like the thesis's 10-15). Every second scan of a
    person gets `hair_mm` of hair. `hard`: each scan in a hard scene of the simulator (torso,
    wall or chair, flying pixels, sometimes a fringe, a beard, glasses or a hand; synth.random_scene)
    with yaw up to +-30 deg."""
    from .synth import random_pose, random_scene, synthesize

    rng = np.random.default_rng(seed)
    for p in range(people):
        identity = np.clip(rng.standard_normal(model.n_components), -3, 3)
        count = scans or int(rng.integers(scan_range[0], scan_range[1] + 1))
        for s in range(count):
            extra = {}
            if hard:
                from .camera import KINECT_V1

                shape = model.instance(identity)
                extra = {"scene": random_scene(rng),
                         "pose": random_pose(model, shape, KINECT_V1, rng, (650.0, 1100.0),
                                             yaw_deg=(-30.0, 30.0))}
            depth, truth = synthesize(model, rng=rng, coefficients=identity,
                                      hair_mm=hair_mm if s % 2 else 0.0, **extra)
            yield f"person{p + 1:02d}", s, depth, truth


def fit_people(model, people, scans, fit_options, *, seed=0, hair_mm=0.0, progress=None,
               scan_model=None, hard=False):
    """Fit `model` to every synthetic scan: a fit table (see dataset.py) with the shape RMSE
    against the truth as one more column. `scan_model` makes the people (default: `model`
    itself, the best case); with another model the people lie outside the fitted span and the
    shape RMSE is not defined (NaN)."""
    import pandas as pd

    from .camera import KINECT_V1
    from .dataset import fit_row
    from .depth import DepthMap, check_depth_map, preprocess
    from .fitting import fit

    rows = []
    maker = scan_model or model
    for person, s, depth, truth in synthetic_people(maker, people, scans, seed=seed, hair_mm=hair_mm,
                                                    hard=hard):
        face = preprocess(DepthMap(check_depth_map(depth, source=f"{person}/{s}"), KINECT_V1))
        result = fit(face, model, fit_options)
        row = fit_row(result, person=person, scan=f"{person}/{s:02d}")
        row["shape_rmse_mm"] = (shape_rmse(model, result.shape_coefficients, truth["shape_coefficients"])
                                if result.ok and maker is model else np.nan)
        rows.append(row)
        if progress:
            progress(1)
    return pd.DataFrame(rows)


FPIRS = (0.01, 0.05, 0.1)


def other_models(fits, model) -> set:
    """The model fingerprints of a fit table's ok fits that are not `model`'s."""
    if "model_fingerprint" not in fits:
        return set()
    return set(fits.model_fingerprint[fits.status == "ok"].astype(str)) - {model.fingerprint}


def enrollable_rows(fits) -> np.ndarray:
    """Which rows of a fit table hold fits `enrol` would take: ok, and not marked too noisy to
    enrol in the column "enrollable" (quality.enrolment_refusal). Rows without a mark (a table
    written before the column existed, or such rows resumed into a newer table) were ok by a
    single, strict residual limit and count as enrollable."""
    ok = (fits.status == "ok").to_numpy()
    if "enrollable" not in fits:
        return ok
    mark = fits["enrollable"].astype(str).str.strip().str.lower()
    return ok & ~mark.isin(["0", "0.0", "false"]).to_numpy()


def enrolment_mask(fits, enrolled: int) -> np.ndarray:
    """Which rows of a fit table (frames in order, index 0..n-1) the protocol enrols: each
    person's first `enrolled` enrollable ones (`enrollable_rows`)."""
    clean = enrollable_rows(fits)
    rank = fits[clean].groupby("person").cumcount().reindex(fits.index).to_numpy()
    return clean & (rank < enrolled)


SCORE_COLUMNS = ("classifier", "stranger", "scan", "truth", "enrolled", "best", "correct", "distance",
                 "evidence", "threshold", "accepted", "pitch_beyond_enrolled_deg")


def open_set_protocol(fits, *, enrolled: int = 5, classifiers=None, target_frr: float = 0.05,
                      quality_weights: bool = True, identity: str = "surface", model=None):
    """The thesis's protocol with every person in turn as the stranger.

    `fits` is a fit table (dataset.py: person, status, quality, and s1..sC or a1..aN in frame
    order); `identity` says which of them is compared (recognition/identity.py); `model`, the
    fitted model, gives the gate its population covariance for "surface" (default: the
    packaged default model, checked against the table's fingerprints). For each fold one
    person is held out; the first `enrolled` well-fitted frames of every other person (ok and
    clean enough to enrol: the column "enrollable") are enrolled, their remaining frames are
    probes, and all the held-out person's frames are strangers who should be rejected. Frames
    whose fit failed are never enrolled; as probes they count as answered "no face" (neither
    right nor wrong, reported apart).

    Returns (summary, scores): per classifier, over all folds, the rank-1 rate of the known
    probes, the share of them falsely rejected by the calibrated gate, the share of strangers
    rejected, the share of known probes both accepted and right (open-set accuracy), DIR at a few
    FPIR, and the probes answered "no face"; and one row per probe, fold and classifier (the gate's
    evidence is the score: higher is more like the claimed person; the whitened distance too;
    and how far the probe is pitched beyond its best match's enrolled frames, NaN without poses).
    When `enrolled` takes every well-fitted frame, nothing is left to probe: known_probes is 0
    and the known probes' rates are NaN (`pointface evaluate` refuses that with a message).
    """
    import pandas as pd

    from .dataset import coefficient_matrix
    from .errors import InputError
    from .recognition import CLASSIFIERS
    from .recognition.identity import TABLE_PREFIX, population
    from .recognition.openset import Identifier
    from .recognition.workflow import pitch_beyond_enrolled

    names = classifiers or list(CLASSIFIERS)
    fits = fits.reset_index(drop=True)
    if "person" not in fits or fits.person.isna().all():
        raise InputError("the fit table has no person column (`pointface fit --table` writes it "
                         "with --person-from-folder)")
    ok = (fits.status == "ok").to_numpy()
    fitted_people = fits.person[ok].nunique()
    if fitted_people < 2:
        raise InputError(f"the protocol needs fitted frames of at least two people (one enrolled, "
                         f"another the stranger); {'only one person has' if fitted_people else 'no one has'} them")
    if identity not in TABLE_PREFIX:
        raise ValueError(f"identity must be one of {', '.join(TABLE_PREFIX)}, got {identity!r}")
    X = coefficient_matrix(fits, TABLE_PREFIX[identity])
    if ok.any() and (X.shape[1] == 0 or not np.isfinite(X[ok]).all()):
        raise InputError(f"the fit table has no identity {identity} for every fitted scan (a "
                         f"table written before pointface fitted it?): fit the scans again, or "
                         f"compare the coefficients")
    if identity == "surface" and ok.any():
        from .fitting.identity_surface import SURFACE_VERSION, recorded_version

        recorded = fits.get("surface_version", pd.Series(np.nan, index=fits.index))[ok]
        versions = {recorded_version(v) for v in recorded}
        if versions != {SURFACE_VERSION}:
            found = " and ".join(str(v) for v in sorted(versions))
            raise InputError(f"the fit table's identity surfaces are of version {found}, this "
                             f"pointface measures version {SURFACE_VERSION}: fit the scans again "
                             f"(`pointface fit SCANS... --table TABLE --resume` refits only those rows), "
                             f"or compare the coefficients")
    weights = fits.quality.to_numpy(float) if quality_weights else np.ones(len(fits))
    if identity == "surface" and model is None:  # the packaged default, if it made the fits
        from .models import load_model

        model = load_model("default")
        others = other_models(fits, model)
        if others:
            raise InputError(f"the fits were made with model {', '.join(sorted(others))}, not the "
                             "default: pass the fitted model (model=...)")
    try:
        covariance, space = population(identity, X.shape[1], model)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    enrol_mask = enrolment_mask(fits, enrolled)
    people = sorted(fits.person.unique())
    # how far each probe is pitched beyond its best match's enrolled frames (workflow.py)
    pitch = fits["rotation_x_deg"].to_numpy(float) if "rotation_x_deg" in fits else np.full(len(fits), np.nan)
    enrolled_pitch = {p: pitch[enrol_mask & (fits.person == p).to_numpy()] for p in people}
    score_rows = []
    for stranger in people:
        is_stranger = (fits.person == stranger).to_numpy()
        train = enrol_mask & ~is_stranger
        probes = ok & (~enrol_mask | is_stranger)  # every frame of the stranger is a probe
        if not train.any() or not probes.any():
            continue
        for name in names:
            ident = Identifier(name, target_frr, covariance, space).fit(X[train], fits.person[train],
                                                                 weights[train])
            matches = ident.identify(X[probes])
            for i, m in zip(np.flatnonzero(probes), matches):
                truth = fits.person.iloc[i]
                score_rows.append({"classifier": name, "stranger": stranger, "scan": fits.scan.iloc[i],
                                   "truth": truth, "enrolled": truth != stranger,
                                   "best": m.best, "correct": m.best == truth, "distance": m.distance,
                                   "evidence": m.evidence, "threshold": m.threshold,
                                   "accepted": m.person is not None,
                                   "pitch_beyond_enrolled_deg": pitch_beyond_enrolled(
                                       enrolled_pitch[m.best], pitch[i])})
    scores = pd.DataFrame(score_rows, columns=SCORE_COLUMNS)
    failed = fits[~ok]
    summary = []
    for name, group in scores.groupby("classifier", sort=False):
        known, strangers = group[group.enrolled], group[~group.enrolled]
        row = {"classifier": name, "folds": group.stranger.nunique(),
               "known_probes": len(known), "stranger_probes": len(strangers),
               "rank1": known.correct.mean(),
               "false_rejection": 1 - known.accepted.mean(),
               "strangers_rejected": 1 - strangers.accepted.mean() if len(strangers) else np.nan,
               "open_set_accuracy": (known.correct & known.accepted).mean()}
        for fpir in FPIRS:
            row[f"dir_at_fpir_{fpir:g}"] = detection_identification_rate(
                known.evidence.to_numpy(), known.correct.to_numpy(), strangers.evidence.to_numpy(), fpir)
        row["no_face_frames"] = len(failed)
        summary.append(row)
    return pd.DataFrame(summary), scores


def detection_identification_rate(known_scores, correct, unknown_scores, fpir: float) -> float:
    """DIR: share of known probes identified correctly with a score above the threshold at which
    at most `fpir` of the unknown probes are (falsely) accepted (scores: higher is more similar)."""
    known_scores, correct = np.asarray(known_scores), np.asarray(correct, bool)
    if len(known_scores) == 0:
        return float("nan")
    if len(unknown_scores) == 0:  # no stranger to be falsely accepted: no threshold to set
        return float("nan")
    ranked = np.sort(np.asarray(unknown_scores))[::-1]
    allowed = int(np.floor(fpir * len(ranked)))
    threshold = ranked[allowed] if allowed < len(ranked) else -np.inf
    return float(np.mean(correct & (known_scores > threshold)))
