"""Open-set identification: a classifier names the most similar enrolled person, a gate accepts
or rejects that claim.

The gate is the same for every classifier, so that their answers are comparable: the probe's
distance to the claimed person's mean in the space whitened by the pooled within-person
covariance (WhitenedDistanceClassifier), in within-person standard deviations per coefficient
and corrected for the uncertainty of a mean of few scans. A scan of the person lands near 1 in
that unit whoever the person is and however many people are enrolled (one included); a stranger
lands farther. The threshold is the (1 - target_frr) quantile of the enrolled scans' own
leave-one-out distances, so that about `target_frr` of genuine probes are rejected.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .classifiers import (WhitenedDistanceClassifier, classifier_from_state, get_state,
                          make_classifier)

DEFAULT_FRR = 0.05
# With fewer genuine leave-one-out distances than this the quantile is a guess: the threshold
# is then no lower than the chi distribution's quantile for the same false-rejection rate.
MIN_GENUINE_FOR_QUANTILE = 20
MAX_GENUINE = 2000  # leave-one-out on a seeded sample beyond this: calibration stays quick


@dataclass(frozen=True)
class Match:
    person: str | None       # None: unknown (rejected by the gate)
    best: str                # the classifier's most similar enrolled person, even when rejected
    score: float             # the classifier's score for `best` (higher is more similar)
    distance: float          # the gate: distance to `best`'s mean, within-person sigmas
    threshold: float         # the gate's limit for this answer
    runner_up: str | None
    runner_up_score: float | None

    def to_dict(self) -> dict:
        return {"person": self.person, "best_match": self.best, "score": self.score,
                "distance": self.distance, "threshold": self.threshold,
                "runner_up": self.runner_up, "runner_up_score": self.runner_up_score}


class Identifier:
    """Open-set identification over identity coefficients.

    classifier : a name from CLASSIFIERS; it decides who is most similar
    target_frr : share of genuine probes the calibrated gate may reject
    """

    def __init__(self, classifier: str = "whitened", target_frr: float = DEFAULT_FRR):
        self.classifier = classifier
        self.target_frr = target_frr

    def fit(self, X, y, sample_weight=None) -> "Identifier":
        X = np.asarray(X, float)
        y = np.asarray(y).astype(str)
        self.classifier_ = make_classifier(self.classifier).fit(X, y, sample_weight=sample_weight)
        self.gate_ = WhitenedDistanceClassifier().fit(X, y, sample_weight=sample_weight)
        self.genuine_ = _genuine_distances(self.gate_, X, y, sample_weight)
        self.threshold_ = calibrated_threshold(self.genuine_, X.shape[1], self.target_frr)
        return self

    @property
    def classes_(self):
        return self.classifier_.classes_

    @property
    def n_features_in_(self) -> int:
        return int(self.classifier_.n_features_in_)

    def gate_distances(self, X) -> np.ndarray:
        """(n, n_classes): the gate's distance of each row to each person."""
        return self.gate_.distances(np.atleast_2d(X)) / np.sqrt(1 + 1 / self.gate_.counts_)

    def identify(self, X, threshold: float | None = None) -> list[Match]:
        """The answer for each row of X: the best match, or unknown beyond the threshold."""
        X = np.atleast_2d(np.asarray(X, float))
        limit = self.threshold_ if threshold is None else float(threshold)
        scores = self.classifier_.class_scores(X)
        gate = self.gate_distances(X)
        index = {c: i for i, c in enumerate(self.gate_.classes_)}
        out = []
        for row, distances in zip(scores, gate):
            order = np.argsort(row)[::-1]
            best = str(self.classes_[order[0]])
            distance = float(distances[index[best]])
            runner = order[1] if len(order) > 1 else None
            out.append(Match(person=best if distance <= limit else None, best=best,
                             score=float(row[order[0]]), distance=distance, threshold=limit,
                             runner_up=None if runner is None else str(self.classes_[runner]),
                             runner_up_score=None if runner is None else float(row[runner])))
        return out

    def identify_fused(self, X, sample_weight=None, threshold: float | None = None) -> Match:
        """One answer for several fits of one probe (a short sequence): their quality-weighted
        mean identity, judged like a single probe (no credit is taken for the frames being
        several: frames of one sequence are not independent)."""
        X = np.atleast_2d(np.asarray(X, float))
        w = np.ones(len(X)) if sample_weight is None else np.asarray(sample_weight, float)
        return self.identify(np.average(X, axis=0, weights=w)[None], threshold)[0]

    # ---- plain-data state (the gallery caches it; no pickle) ----------------------------------
    def get_state(self) -> tuple[dict, dict]:
        clf_params, clf_arrays = get_state(self.classifier_)
        gate_params, gate_arrays = get_state(self.gate_)
        params = {"classifier": self.classifier, "target_frr": self.target_frr,
                  "threshold": self.threshold_, "classifier_state": clf_params,
                  "gate_state": gate_params}
        arrays = {**{f"classifier.{k}": v for k, v in clf_arrays.items()},
                  **{f"gate.{k}": v for k, v in gate_arrays.items()}, "genuine": self.genuine_}
        return params, arrays

    @classmethod
    def from_state(cls, params: dict, arrays: dict) -> "Identifier":
        try:
            self = cls(params["classifier"], float(params["target_frr"]))
            self.threshold_ = float(params["threshold"])
            self.genuine_ = np.asarray(arrays["genuine"], float)
            pick = lambda prefix: {k[len(prefix):]: v for k, v in arrays.items() if k.startswith(prefix)}
            self.classifier_ = classifier_from_state(params["classifier_state"], pick("classifier."))
            self.gate_ = classifier_from_state(params["gate_state"], pick("gate."))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"not a stored identifier ({exc})") from None
        if list(self.gate_.classes_) != list(self.classifier_.classes_) or not np.isfinite(self.threshold_):
            raise ValueError("not a stored identifier (inconsistent)")
        return self


def _genuine_distances(gate, X, y, sample_weight) -> np.ndarray:
    """Each enrolled scan's gate distance to its own person's mean without it, with the
    within-person covariance also estimated without it (an in-sample covariance would make these
    distances smaller than a new probe's), corrected like a probe's for the size of that mean.
    People with one scan have none. At most MAX_GENUINE scans, a seeded sample beyond."""
    from .classifiers import pooled_scatter, shrunk_covariance

    w = np.ones(len(X)) if sample_weight is None else np.asarray(sample_weight, float)
    keep = w > 0
    X, y, w = X[keep], np.asarray(y)[keep], w[keep]
    classes, codes = np.unique(y, return_inverse=True)
    scatter, dof, shrinkage, means = pooled_scatter(X, codes, w)
    relative = w / w.mean()
    k = X.shape[1]
    candidates = np.flatnonzero(np.bincount(codes)[codes] >= 2)
    if len(candidates) > MAX_GENUINE:
        candidates = np.sort(np.random.default_rng(0).choice(candidates, MAX_GENUINE, replace=False))
    out = []
    for i in candidates:
        c = codes[i]
        total = w[codes == c].sum()
        others = (codes == c) & (np.arange(len(X)) != i)
        residual = X[i] - means[c]
        without = scatter - relative[i] * total / (total - w[i]) * np.outer(residual, residual)
        cov = shrunk_covariance(without, dof - 1, shrinkage)
        offset = residual * total / (total - w[i])  # x_i minus the mean of the others
        n_eff = w[others].sum() ** 2 / (w[others] ** 2).sum()
        d2 = offset @ np.linalg.solve(cov, offset) / k
        out.append(np.sqrt(max(d2, 0.0)) / np.sqrt(1 + 1 / n_eff))
    return np.asarray(out)


def calibrated_threshold(genuine: np.ndarray, k: int, target_frr: float) -> float:
    """The gate distance beyond which about `target_frr` of genuine probes fall: the quantile of
    the leave-one-out distances, and with few of them no lower than the chi distribution's
    (k degrees of freedom, in the per-coefficient unit)."""
    from scipy.stats import chi2

    theoretical = float(np.sqrt(chi2.ppf(1 - target_frr, k) / k))
    if len(genuine) < MIN_GENUINE_FOR_QUANTILE:
        return max(theoretical, float(np.max(genuine)) if len(genuine) else theoretical)
    return float(np.quantile(genuine, 1 - target_frr))
