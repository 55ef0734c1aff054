"""Open-set identification: a classifier names the most similar enrolled person, a gate accepts
or rejects that claim.

The gate is the same for every classifier, so that their answers are comparable. It weighs the
evidence that the probe x is the claimed person c rather than anyone at all, as a log-likelihood
ratio (a two-covariance model, as in PLDA):

    evidence = log N(x; mean_c, W (1 + 1/n_c)) - log N(x; population mean, A)
    A = B + beta P + W (1 + 1/n_min)

W is the pooled within-person covariance of the enrolled scans (Ledoit-Wolf shrunk, so that a
handful of scans is enough), n_c the effective number of c's scans, and B the covariance of
identities in the population: the model's own (the identity matrix for shape coefficients in
sigmas; for identity surfaces the surface covariance the model's components make). A probe
that is near c but ordinary for anyone scores less than one near c and unusual for the
population. B of identity surfaces has the rank of the model (20 of 104 cells), but real faces
also differ outside the model's span (that is why the surface is compared): P projects onto the
directions B leaves out, and beta is the enrolled people's spread there (at least a person's
own). With W (1 + 1/n_min) in A, "anyone" is never narrower than any enrolled person in any
direction, so the evidence falls for a probe far from everyone (a fringe, a hand, glasses)
instead of growing with its distance. The threshold is the `target_frr` quantile of the enrolled scans' own leave-one-out
evidence, so that about `target_frr` of genuine probes are rejected; with fewer than
MIN_GENUINE_FOR_QUANTILE of them it is no higher than 0 (as likely c as anyone).

Measured on kinect2-faces (session 8, the same version-1 identity surfaces, BENCHMARKS.md
"Recognition"): against the whitened distance to the claimed person alone, detection at 5 %
false acceptance (DIR) 53.0 -> 58.4 %, and at the same 14.5 % of genuine probes rejected,
strangers rejected 43.7 -> 74.6 %. (Version 2 surfaces, session 9: DIR 73.7 %.)

The whitened distance to the claimed person (in within-person standard deviations per value) is
still reported with every answer.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .classifiers import (WhitenedDistanceClassifier, classifier_from_state, get_state,
                          make_classifier)

DEFAULT_FRR = 0.05
# With fewer genuine leave-one-out scores than this the quantile is a guess: the threshold is
# then no higher than 0 nor than the lowest of them.
MIN_GENUINE_FOR_QUANTILE = 20
MAX_GENUINE = 2000  # leave-one-out on a seeded sample beyond this: calibration stays quick


@dataclass(frozen=True)
class Match:
    person: str | None       # None: unknown (rejected by the gate)
    best: str                # the classifier's most similar enrolled person, even when rejected
    score: float             # the classifier's score for `best` (higher is more similar)
    distance: float          # distance to `best`'s mean, within-person sigmas (reported)
    evidence: float          # the gate: log-likelihood ratio of `best` against anyone
    threshold: float         # the gate's limit for `evidence` in this answer
    runner_up: str | None
    runner_up_score: float | None

    def to_dict(self) -> dict:
        return {"person": self.person, "best_match": self.best, "score": self.score,
                "distance": self.distance, "evidence": self.evidence,
                "threshold": self.threshold,
                "runner_up": self.runner_up, "runner_up_score": self.runner_up_score}


class Identifier:
    """Open-set identification over identity vectors (coefficients or identity surfaces).

    classifier : a name from CLASSIFIERS; it decides who is most similar
    target_frr : share of genuine probes the calibrated gate may reject
    population_covariance : (k, k) covariance of identities in the population (B above); None:
        the identity matrix, right for shape coefficients in sigmas
        (`identity.population` gives it for a model and identity)
    space : (k, r) orthonormal columns spanning the space the identities live in, when it is
        smaller than k (identity surfaces have their rigid part taken out:
        `identity.population`); everything is compared in its coordinates. None: all of it.
        Without it the directions no identity has would add a constant to every evidence
        ("anyone" is widened there, a person is not): about +8 nats for identity surfaces.
    """

    def __init__(self, classifier: str = "whitened", target_frr: float = DEFAULT_FRR,
                 population_covariance=None, space=None):
        self.classifier = classifier
        self.target_frr = target_frr
        self.population_covariance = population_covariance
        self.space = space

    def fit(self, X, y, sample_weight=None) -> "Identifier":
        X = np.asarray(X, float)
        y = np.asarray(y).astype(str)
        k = X.shape[1]
        population = (np.eye(k) if self.population_covariance is None
                      else np.asarray(self.population_covariance, float))
        if population.shape != (k, k) or not np.all(np.isfinite(population)):
            raise ValueError(f"population_covariance must be a finite ({k}, {k}) matrix")
        self.space_ = None if self.space is None else _checked_space(self.space, k)
        if self.space_ is not None:
            X, population = X @ self.space_, self.space_.T @ population @ self.space_
        self.classifier_ = make_classifier(self.classifier).fit(X, y, sample_weight=sample_weight)
        self.gate_ = WhitenedDistanceClassifier().fit(X, y, sample_weight=sample_weight)
        w = np.ones(len(X)) if sample_weight is None else np.asarray(sample_weight, float)
        self.population_mean_ = np.average(X[w > 0], axis=0, weights=w[w > 0])
        self.within_ = _within(X, y, w)
        self.population_ = _anyone_beyond_within(population, self.within_, X, y, w)
        self.min_count_ = float(self.gate_.counts_.min())
        self.genuine_ = _genuine_evidence(X, y, w, self.population_, self.min_count_)
        self.threshold_ = calibrated_threshold(self.genuine_, self.target_frr)
        self._prepare()
        return self

    def _prepare(self):
        """The factorisations every probe needs, once."""
        self._within_logdet = np.linalg.slogdet(self.within_)[1]
        total = self.population_ + self.within_ * (1 + 1 / self.min_count_)
        self._total_logdet = np.linalg.slogdet(total)[1]
        self._total_inverse = np.linalg.inv(total)

    @property
    def classes_(self):
        return self.classifier_.classes_

    @property
    def n_features_in_(self) -> int:
        """The length of the identity vectors it takes (before `space`)."""
        return int(self.classifier_.n_features_in_ if self.space_ is None else len(self.space_))

    def _coordinates(self, X) -> np.ndarray:
        X = np.atleast_2d(np.asarray(X, float))
        return X if self.space_ is None else X @ self.space_

    def gate_distances(self, X) -> np.ndarray:
        """(n, n_classes): each row's whitened distance to each person, corrected for the size
        of the person's mean (within-person sigmas per value)."""
        return self._gate_distances(self._coordinates(X))

    def _gate_distances(self, Z) -> np.ndarray:
        return self.gate_.distances(Z) / np.sqrt(1 + 1 / self.gate_.counts_)

    def evidence(self, X) -> np.ndarray:
        """(n, n_classes): the gate's log-likelihood ratio of each row being each person rather
        than anyone (higher: more evidence for the person)."""
        Z = self._coordinates(X)
        return self._evidence(Z, self._gate_distances(Z))

    def _evidence(self, X, distances) -> np.ndarray:
        """evidence() of rows already in the space's coordinates, with their gate distances."""
        k = X.shape[1]
        inflation = 1 + 1 / self.gate_.counts_
        person = -0.5 * (k * np.log(inflation) + self._within_logdet + k * distances ** 2)
        offset = X - self.population_mean_
        anyone = -0.5 * (self._total_logdet
                         + np.einsum("ij,jk,ik->i", offset, self._total_inverse, offset))
        return person - anyone[:, None]

    def identify(self, X, threshold: float | None = None) -> list[Match]:
        """The answer for each row of X: the best match, or unknown when the evidence for it is
        below the threshold."""
        Z = self._coordinates(X)
        limit = self.threshold_ if threshold is None else float(threshold)
        scores = self.classifier_.class_scores(Z)
        distances = self._gate_distances(Z)
        evidence = self._evidence(Z, distances)
        index = {c: i for i, c in enumerate(self.gate_.classes_)}
        out = []
        for row, distance_row, evidence_row in zip(scores, distances, evidence):
            order = np.argsort(row)[::-1]
            best = str(self.classes_[order[0]])
            j = index[best]
            runner = order[1] if len(order) > 1 else None
            out.append(Match(person=best if evidence_row[j] >= limit else None, best=best,
                             score=float(row[order[0]]), distance=float(distance_row[j]),
                             evidence=float(evidence_row[j]), threshold=limit,
                             runner_up=None if runner is None else str(self.classes_[runner]),
                             runner_up_score=None if runner is None else float(row[runner])))
        return out

    def identify_fused(self, X, sample_weight=None, threshold: float | None = None) -> Match:
        """One answer for several fits of one probe (a short sequence): the classifier judges
        their quality-weighted mean identity, and the gate the frames' quality-weighted mean
        evidence for that person against the single-frame limit. No credit is taken for the
        frames being several (frames of one sequence are not independent), and none is given
        away: the mean identity judged like one frame looked closer to everyone, so a fused
        stranger was accepted more often than a single frame (kinect2-faces, 6 frames: strangers
        rejected 57.4 % that way, 98.1 % by the mean evidence; BENCHMARKS.md "Recognition").
        The answer's `distance` and `score` are the mean identity's, its `evidence` the mean."""
        X = np.atleast_2d(np.asarray(X, float))
        w = np.ones(len(X)) if sample_weight is None else np.asarray(sample_weight, float)
        answer = self.identify(np.average(X, axis=0, weights=w)[None], threshold)[0]
        person = list(self.gate_.classes_).index(answer.best)
        evidence = float(np.average(self.evidence(X)[:, person], weights=w))
        return replace(answer, evidence=evidence,
                       person=answer.best if evidence >= answer.threshold else None)

    # ---- plain-data state (the gallery caches it; no pickle) ----------------------------------
    def get_state(self) -> tuple[dict, dict]:
        clf_params, clf_arrays = get_state(self.classifier_)
        gate_params, gate_arrays = get_state(self.gate_)
        params = {"classifier": self.classifier, "target_frr": self.target_frr,
                  "threshold": self.threshold_, "classifier_state": clf_params,
                  "gate_state": gate_params, "min_count": self.min_count_}
        arrays = {**{f"classifier.{k}": v for k, v in clf_arrays.items()},
                  **{f"gate.{k}": v for k, v in gate_arrays.items()}, "genuine": self.genuine_,
                  "population": self.population_, "population_mean": self.population_mean_,
                  "within": self.within_}
        if self.space_ is not None:
            arrays["space"] = self.space_
        return params, arrays

    @classmethod
    def from_state(cls, params: dict, arrays: dict) -> "Identifier":
        try:
            self = cls(params["classifier"], float(params["target_frr"]))
            if not 0 < self.target_frr < 1:
                raise ValueError("target_frr out of range")
            self.threshold_ = float(params["threshold"])
            self.min_count_ = float(params["min_count"])
            if not self.min_count_ >= 1:
                raise ValueError("min_count out of range")
            self.genuine_ = np.asarray(arrays["genuine"], float)
            pick = lambda prefix: {k[len(prefix):]: v for k, v in arrays.items() if k.startswith(prefix)}
            self.classifier_ = classifier_from_state(params["classifier_state"], pick("classifier."))
            self.gate_ = classifier_from_state(params["gate_state"], pick("gate."))
            if type(self.gate_) is not WhitenedDistanceClassifier or not np.all(self.gate_.counts_ >= 1):
                raise ValueError("not the gate pointface stores")
            k = self.gate_.n_features_in_
            self.population_ = np.asarray(arrays["population"], float)
            self.population_mean_ = np.asarray(arrays["population_mean"], float)
            self.within_ = np.asarray(arrays["within"], float)
            if (self.population_.shape != (k, k) or self.within_.shape != (k, k)
                    or self.population_mean_.shape != (k,)):
                raise ValueError("array shapes do not match")
            if not all(np.all(np.isfinite(a)) for a in (self.population_, self.within_,
                                                        self.population_mean_, self.genuine_)):
                raise ValueError("values that are not finite")
            np.linalg.cholesky(self.within_)  # positive definite, or LinAlgError
            if np.linalg.eigvalsh((self.population_ + self.population_.T) / 2).min() < -1e-9 * max(
                    1.0, float(np.abs(self.population_).max())):
                raise ValueError("the population covariance is not positive semi-definite")
            self.space_ = None if "space" not in arrays else _checked_space(arrays["space"], None)
            if self.space_ is not None and self.space_.shape[1] != k:
                raise ValueError("the space does not match the arrays")
            self.population_covariance = self.population_
            self._prepare()
        except (KeyError, TypeError, ValueError, np.linalg.LinAlgError) as exc:
            raise ValueError(f"not a stored identifier ({exc})") from None
        if list(self.gate_.classes_) != list(self.classifier_.classes_) or not np.isfinite(self.threshold_):
            raise ValueError("not a stored identifier (inconsistent)")
        return self


def _checked_space(space, k) -> np.ndarray:
    """`space` as a float array with k rows (any when k is None) of orthonormal columns."""
    space = np.asarray(space, float)
    if (space.ndim != 2 or (k is not None and len(space) != k) or space.shape[1] > len(space)
            or not np.all(np.isfinite(space))
            or not np.allclose(space.T @ space, np.eye(space.shape[1]), atol=1e-8)):
        raise ValueError(f"space must be a ({k if k is not None else 'k'}, r) matrix of orthonormal columns")
    return space


def _within(X, y, w) -> np.ndarray:
    """The gate's within-person covariance W (as the whitened classifier's), its eigenvalues
    floored like that classifier's whitening so that both describe one covariance."""
    from .classifiers import within_person_covariance

    keep = w > 0
    _, codes = np.unique(np.asarray(y)[keep], return_inverse=True)
    cov = within_person_covariance(X[keep], codes, w[keep])
    values, vectors = np.linalg.eigh((cov + cov.T) / 2)
    values = np.maximum(values, 1e-9 * values.max())
    return (vectors * values) @ vectors.T


def _anyone_beyond_within(population, within, X, y, w) -> np.ndarray:
    """B + beta P (see the module): the population covariance, widened in the directions it
    leaves out by the enrolled people's spread there, and at least by a person's own."""
    values, vectors = np.linalg.eigh((population + population.T) / 2)
    span = vectors[:, values > 1e-9 * max(values.max(), 1e-300)]
    outside = np.eye(len(population)) - span @ span.T
    rank = float(np.trace(outside))
    if rank < 0.5:  # B has every direction (coefficients in sigmas): nothing left out
        return population
    keep = w > 0
    people, codes = np.unique(np.asarray(y)[keep], return_inverse=True)
    means = np.stack([np.average(X[keep][codes == c], axis=0, weights=w[keep][codes == c])
                      for c in range(len(people))])
    between = 0.0
    if len(means) > 1:
        off = (means - means.mean(axis=0)) @ outside
        between = float((off ** 2).sum() / (len(means) - 1) / rank)
    own = float(np.trace(outside @ within @ outside) / rank)
    return population + max(between, own) * outside


def _genuine_evidence(X, y, w, anyone_beyond_within, min_count) -> np.ndarray:
    """Each enrolled scan's evidence for its own person without it: the person's mean, W and
    the population mean estimated without it (an in-sample estimate would make a scan look
    closer to its person than a new probe is), corrected like a probe's for the size of that
    mean. People with one scan have none. At most MAX_GENUINE scans, a seeded sample beyond.
    The shrinkage of W and the population's width are the full enrolment's (one of many scans;
    recomputing them per scan costs a Ledoit-Wolf estimate each)."""
    from .classifiers import pooled_scatter, shrunk_covariance

    keep = w > 0
    X, y, w = X[keep], np.asarray(y)[keep], w[keep]
    classes, codes = np.unique(y, return_inverse=True)
    scatter, dof, shrinkage, means = pooled_scatter(X, codes, w)
    relative = w / w.mean()
    weighted_sum, weight_total = (w[:, None] * X).sum(axis=0), w.sum()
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
        inflated = cov * (1 + 1 / n_eff)
        person = -0.5 * (np.linalg.slogdet(inflated)[1] + offset @ np.linalg.solve(inflated, offset))
        centred = X[i] - (weighted_sum - w[i] * X[i]) / (weight_total - w[i])
        everyone = anyone_beyond_within + cov * (1 + 1 / min(min_count, n_eff))
        anyone = -0.5 * (np.linalg.slogdet(everyone)[1] + centred @ np.linalg.solve(everyone, centred))
        out.append(person - anyone)
    return np.asarray(out)


def calibrated_threshold(genuine: np.ndarray, target_frr: float) -> float:
    """The evidence below which about `target_frr` of genuine probes fall: the quantile of the
    leave-one-out evidence, and with few of them no higher than 0 (as likely the person as
    anyone) nor than the lowest of them."""
    if len(genuine) < MIN_GENUINE_FOR_QUANTILE:
        return min(0.0, float(np.min(genuine))) if len(genuine) else 0.0
    return float(np.quantile(genuine, target_frr))
