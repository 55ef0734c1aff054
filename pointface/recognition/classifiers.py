"""The thesis's classifiers as scikit-learn estimators over identity vectors (shape coefficients
in sigmas, or identity surfaces in mm: recognition/identity.py).

- MinimumDistanceClassifier: nearest person mean (thesis 6.2.3 / 7.1).
- WeightedDistanceClassifier: the modified distance of thesis eq. 7.1, each coefficient weighted;
  weights "model" (1: the model's own variance, for coefficients in sigmas) or "learned"
  (1 / pooled within-person variance from the enrolment).
- WhitenedDistanceClassifier: nearest person mean in the space whitened by the pooled
  within-person covariance (shrunk towards a multiple of the identity so that a handful of scans
  is enough): eq. 7.1 with the full covariance, the metric of LDA. Its distance, in within-person
  standard deviations, is also what the open-set gate measures (openset.py).
- SVMClassifier: one-versus-all SVMs, winner takes all by decision value (thesis 7.3), with
  linear, quadratic or polynomial (cubic) kernels.

`class_scores` (n, n_classes) is "higher is more like this person" for all of them (negative
distances for the distance classifiers). Every fit accepts `sample_weight` (the fits' quality).

A trained classifier is plain data: `get_state()` gives JSON-ready parameters and numpy arrays,
`classifier_from_state` rebuilds it; the SVMs' decision values are computed here from their
support vectors, so nothing of scikit-learn's internals (and no pickle) is ever stored.
"""
from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator, ClassifierMixin
from sklearn.utils.validation import check_is_fitted, validate_data


def _sklearn_decision(scores):
    """scikit-learn's convention: one column per class, but a single one for two classes."""
    return scores[:, 1] - scores[:, 0] if scores.shape[1] == 2 else scores


def _codes(y):
    from sklearn.utils.multiclass import check_classification_targets

    check_classification_targets(y)
    return np.unique(y, return_inverse=True)


def _weighted(X, y, sample_weight):
    """X, y and the weights, without the samples of weight 0 (a person may drop out)."""
    if sample_weight is None:
        return X, y, np.ones(len(X))
    w = np.asarray(sample_weight, float)
    if w.shape != (len(X),) or not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
        raise ValueError("sample_weight must be finite and non-negative, one weight per sample, and "
                         "the weights must not all be zero")
    keep = w > 0
    return X[keep], y[keep], w[keep]


def pooled_scatter(X, codes, weights):
    """The pooled within-person scatter of X (people by integer `codes`), weighted (weights
    relative to their mean): (scatter (k, k), degrees of freedom, Ledoit-Wolf shrinkage, means)."""
    means = np.stack([np.average(X[codes == c], axis=0, weights=weights[codes == c])
                      for c in range(codes.max() + 1)])
    residual = (X - means[codes]) * np.sqrt(weights / weights.mean())[:, None]
    dof = len(X) - (codes.max() + 1)
    shrinkage = 1.0
    scale = max(float(np.abs(X).max()), 1.0) if X.size else 1.0
    if dof > 1 and np.abs(residual).max(initial=0.0) > 1e-9 * scale:  # not rounding: real scatter
        from sklearn.covariance import ledoit_wolf_shrinkage

        shrinkage = float(ledoit_wolf_shrinkage(residual, assume_centered=True))
    return residual.T @ residual, dof, shrinkage, means


def shrunk_covariance(scatter, dof, shrinkage) -> np.ndarray:
    """scatter / dof shrunk towards tr/k times the identity; the identity when there is nothing."""
    k = scatter.shape[0]
    if dof < 1:
        return np.eye(k)
    cov = scatter / dof
    target = np.trace(cov) / k
    if not target > 1e-12:  # no scatter at all (duplicates, rounding): nothing to whiten by
        return np.eye(k)
    return (1 - shrinkage) * cov + shrinkage * target * np.eye(k)


def within_person_covariance(X, codes, weights) -> np.ndarray:
    """The pooled within-person covariance of X, weighted, shrunk towards tr/k times the identity
    by the Ledoit-Wolf amount (so that it is well conditioned with few scans per person)."""
    scatter, dof, shrinkage, _ = pooled_scatter(X, codes, weights)
    return shrunk_covariance(scatter, dof, shrinkage)


class _CentroidClassifier(ClassifierMixin, BaseEstimator):
    """Nearest person mean under the distance ||T (x - mean)||, T from `_transform`."""

    _state_arrays = ("centroids_", "transform_", "counts_")

    def _transform(self, X, codes, weights):
        return np.eye(X.shape[1])

    def fit(self, X, y, sample_weight=None):
        X, y = validate_data(self, X, y)
        X, y, w = _weighted(X, y, sample_weight)
        self.classes_, codes = _codes(y)
        self.centroids_ = np.stack([np.average(X[codes == i], axis=0, weights=w[codes == i])
                                    for i in range(len(self.classes_))])
        # effective number of scans per person (Kish): what the mean's own uncertainty depends on
        self.counts_ = np.array([w[codes == i].sum() ** 2 / (w[codes == i] ** 2).sum()
                                 for i in range(len(self.classes_))])
        self.transform_ = self._transform(X, codes, w)
        return self

    def distances(self, X):
        """(n, n_classes): the distance of each row to each person's mean."""
        check_is_fitted(self)
        X = validate_data(self, X, reset=False)
        z = (X[:, None, :] - self.centroids_[None]) @ self.transform_.T
        return np.sqrt((z ** 2).sum(axis=2))

    def class_scores(self, X):
        """(n, n_classes): minus the distance to each person's mean."""
        return -self.distances(X)

    def decision_function(self, X):
        return _sklearn_decision(self.class_scores(X))

    def predict(self, X):
        scores = self.class_scores(X)
        return self.classes_[np.argmax(scores, axis=1)]


class MinimumDistanceClassifier(_CentroidClassifier):
    """Nearest person mean in Euclidean distance (of coefficients in sigmas, or surfaces in mm)."""

    def __init__(self):
        pass


class WeightedDistanceClassifier(_CentroidClassifier):
    """Nearest person mean with per-coefficient weights (thesis eq. 7.1).

    weights : "learned" (default) = 1 / pooled within-person variance of each coefficient, so
        that coefficients a person cannot hold steady across scans count less; "model" = 1.
    """

    def __init__(self, *, weights: str = "learned"):
        self.weights = weights

    def _transform(self, X, codes, w):
        if self.weights == "model":
            return np.eye(X.shape[1])
        if self.weights != "learned":
            raise ValueError(f"weights must be 'learned' or 'model', got {self.weights!r}")
        var = np.diag(within_person_covariance(X, codes, w))
        return np.diag(1.0 / np.sqrt(var + 1e-6))


class WhitenedDistanceClassifier(_CentroidClassifier):
    """Nearest person mean in the space whitened by the pooled within-person covariance; the
    distance is in within-person standard deviations per coefficient (about 1 for a scan of the
    person, whatever the number of coefficients)."""

    def __init__(self):
        pass

    def _transform(self, X, codes, w):
        cov = within_person_covariance(X, codes, w)
        values, vectors = np.linalg.eigh(cov)
        values = np.maximum(values, 1e-9 * values.max())
        return (vectors / np.sqrt(values)).T / np.sqrt(X.shape[1])


KERNELS = {"linear": {"kernel": "linear"},
           "quadratic": {"kernel": "poly", "degree": 2, "coef0": 1.0},
           "polynomial": {"kernel": "poly", "degree": 3, "coef0": 1.0}}


class SVMClassifier(ClassifierMixin, BaseEstimator):
    """One-versus-all SVMs, winner takes all by decision value (thesis 7.3)."""

    # The one-versus-all SVMs share their support vectors (every one is an enrolled scan): they
    # are stored once (samples_), each SVM's as indices into them (support_). With 1000 people a
    # probe's kernel is then 7000 products, not 50,000, and the cached state a tenth the size.
    _state_arrays = ("samples_", "support_", "dual_coef_", "intercept_", "offsets_")

    def __init__(self, *, kernel: str = "polynomial", C: float = 10.0):
        self.kernel = kernel
        self.C = C

    def fit(self, X, y, sample_weight=None):
        from sklearn.svm import SVC

        if self.kernel not in KERNELS:
            raise ValueError(f"kernel must be one of {sorted(KERNELS)}, got {self.kernel!r}")
        X, y = validate_data(self, X, y)
        X, y, w = _weighted(X, y, sample_weight)
        self.classes_, codes = _codes(y)
        variance = X.var()
        self.gamma_ = 1.0 / (X.shape[1] * variance) if variance > 0 else 1.0  # gamma="scale"
        support, duals, intercepts, offsets = [], [], [], [0]
        if len(self.classes_) > 1:
            for c in range(len(self.classes_)):
                svc = SVC(C=self.C, gamma=self.gamma_, **KERNELS[self.kernel])
                svc.fit(X, codes == c, sample_weight=w)
                sign = 1.0 if svc.classes_[1] else -1.0  # decision > 0 means "this person"
                support.append(svc.support_)
                duals.append(sign * svc.dual_coef_[0])
                intercepts.append(sign * svc.intercept_[0])
                offsets.append(offsets[-1] + len(svc.support_))
        else:  # one person: every probe is most like them; the open-set gate decides
            support, duals, intercepts = [np.zeros(0, np.int64)], [np.zeros(0)], [0.0]
            offsets.append(0)
        rows = np.concatenate(support).astype(np.int64)
        used = np.unique(rows)
        self.samples_ = X[used]
        self.support_ = np.searchsorted(used, rows).astype(np.int64)
        self.dual_coef_ = np.concatenate(duals)
        self.intercept_ = np.asarray(intercepts, float)
        self.offsets_ = np.asarray(offsets, np.int64)
        return self

    def _kernel(self, X):
        """(n, len(samples_)): the kernel of each row with each stored sample."""
        k = X @ self.samples_.T
        spec = KERNELS[self.kernel]
        if spec["kernel"] == "linear":
            return k
        return (self.gamma_ * k + spec["coef0"]) ** spec["degree"]

    def class_scores(self, X):
        """(n, n_classes): each one-versus-all SVM's decision value."""
        check_is_fitted(self)
        X = validate_data(self, X, reset=False)
        if len(self.classes_) == 1:
            return np.zeros((len(X), 1))
        weighted = self._kernel(X)[:, self.support_] * self.dual_coef_
        per_class = np.add.reduceat(weighted, self.offsets_[:-1], axis=1)
        empty = self.offsets_[1:] == self.offsets_[:-1]  # reduceat repeats a column for those
        per_class[:, empty] = 0.0
        return per_class + self.intercept_

    def decision_function(self, X):
        return _sklearn_decision(self.class_scores(X))

    def predict(self, X):
        scores = self.class_scores(X)
        return self.classes_[np.argmax(scores, axis=1)]


CLASSIFIERS = {
    "min-distance": lambda: MinimumDistanceClassifier(),
    "weighted": lambda: WeightedDistanceClassifier(weights="learned"),
    "whitened": lambda: WhitenedDistanceClassifier(),
    "svm-linear": lambda: SVMClassifier(kernel="linear"),
    "svm-quadratic": lambda: SVMClassifier(kernel="quadratic"),
    "svm": lambda: SVMClassifier(kernel="polynomial"),
}
DEFAULT_CLASSIFIER = "whitened"  # best in `pointface evaluate` on real people: see BENCHMARKS.md


def make_classifier(name: str):
    try:
        return CLASSIFIERS[name]()
    except KeyError:
        raise ValueError(f"unknown classifier {name!r}; choose from {', '.join(CLASSIFIERS)}") from None


def get_state(classifier) -> tuple[dict, dict]:
    """(JSON-ready parameters, {name: numpy array}) that `classifier_from_state` rebuilds from."""
    check_is_fitted(classifier)
    params = {"type": type(classifier).__name__, "params": classifier.get_params(),
              "classes": [str(c) for c in classifier.classes_],
              "n_features_in": int(classifier.n_features_in_),
              "gamma": float(getattr(classifier, "gamma_", 0.0))}
    arrays = {name: np.asarray(getattr(classifier, name)) for name in classifier._state_arrays}
    return params, arrays


_TYPES = {cls.__name__: cls for cls in (MinimumDistanceClassifier, WeightedDistanceClassifier,
                                        WhitenedDistanceClassifier, SVMClassifier)}


def classifier_from_state(params: dict, arrays: dict):
    """The classifier `get_state` described. ValueError when the state is not one it wrote (a
    gallery's cache is data from a file: it is checked before anything is computed with it)."""
    try:
        cls = _TYPES[params["type"]]
        clf = cls(**params["params"])
        clf.classes_ = np.array(params["classes"], dtype=object).astype(str)
        clf.n_features_in_ = int(params["n_features_in"])
        if cls is SVMClassifier:
            clf.gamma_ = float(params["gamma"])
            if clf.kernel not in KERNELS or not (np.isfinite(clf.gamma_) and clf.gamma_ > 0
                                                 and np.isfinite(float(clf.C)) and clf.C > 0):
                raise ValueError("SVM parameters out of range")
        elif cls is WeightedDistanceClassifier and clf.weights not in ("learned", "model"):
            raise ValueError("unknown weights")
        for name in cls._state_arrays:
            integer = name in ("offsets_", "support_")
            value = np.asarray(arrays[name], dtype=np.int64 if integer else float)
            if not integer and not np.all(np.isfinite(value)):
                raise ValueError(f"{name} holds values that are not finite")
            setattr(clf, name, value)
        n, k = len(clf.classes_), clf.n_features_in_
        if cls is not SVMClassifier:
            shapes_ok = (clf.centroids_.shape == (n, k) and clf.transform_.shape == (k, k)
                         and clf.counts_.shape == (n,))
        else:
            m = len(clf.samples_) if clf.samples_.ndim == 2 else -1
            shapes_ok = (clf.samples_.ndim == 2 and clf.samples_.shape[1] == k
                         and clf.support_.ndim == 1 and clf.offsets_.shape == (n + 1,)
                         and clf.intercept_.shape == (n,) and clf.dual_coef_.shape == clf.support_.shape
                         and clf.offsets_[0] == 0 and clf.offsets_[-1] == len(clf.support_)
                         and bool(np.all(np.diff(clf.offsets_) >= 0))
                         and (len(clf.support_) == 0
                              or (0 <= clf.support_.min() and clf.support_.max() < m)))
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
        raise ValueError(f"not a stored classifier ({exc})") from None
    if not shapes_ok:
        raise ValueError("not a stored classifier (array shapes do not match)")
    return clf
