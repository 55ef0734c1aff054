"""Open-set identification: the best match, or "unknown" when its score falls below a threshold
calibrated on the enrolled scans by leave-one-out to a target false-rejection rate."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .classifiers import make_classifier

DEFAULT_FRR = 0.05
MAX_LOO_SAMPLES = 300  # leave-one-out on a seeded subset beyond this: calibration stays quick


@dataclass(frozen=True)
class Match:
    person: str | None      # None: unknown
    score: float
    best: str               # the best-scoring enrolled person, even when rejected
    runner_up: str | None
    runner_up_score: float | None


def genuine_scores_loo(name: str, X: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Each enrolled scan scored against its own person by a classifier trained without it
    (people with a single scan are skipped: without it they are not enrolled at all)."""
    scores = []
    order = np.arange(len(X))
    if len(X) > MAX_LOO_SAMPLES:
        order = np.random.default_rng(0).choice(len(X), MAX_LOO_SAMPLES, replace=False)
    for i in order:
        keep = np.arange(len(X)) != i
        if (y[keep] == y[i]).sum() == 0:
            continue
        clf = make_classifier(name).fit(X[keep], y[keep])
        column = int(np.flatnonzero(clf.classes_ == y[i])[0])
        scores.append(clf.class_scores(X[i:i + 1])[0, column])
    return np.asarray(scores)


def calibrate_threshold(name: str, X: np.ndarray, y: np.ndarray, target_frr: float = DEFAULT_FRR) -> float:
    """The score below which only `target_frr` of genuine (leave-one-out) scores fall."""
    scores = genuine_scores_loo(name, X, y)
    if scores.size == 0:
        return float("-inf")  # nothing to calibrate on: accept every best match
    return float(np.quantile(scores, target_frr))


def identify(classifier, X: np.ndarray, threshold: float) -> list[Match]:
    """Best match per row of X, rejected as unknown below `threshold`."""
    scores = classifier.class_scores(np.atleast_2d(X))
    out = []
    for row in scores:
        order = np.argsort(row)[::-1]
        best = classifier.classes_[order[0]]
        runner = classifier.classes_[order[1]] if len(order) > 1 else None
        score = float(row[order[0]])
        out.append(Match(person=str(best) if score >= threshold else None, score=score, best=str(best),
                         runner_up=None if runner is None else str(runner),
                         runner_up_score=None if runner is None else float(row[order[1]])))
    return out
