"""The thesis's classifiers as scikit-learn estimators over identity coefficients (in sigmas).

- MinimumDistanceClassifier: nearest class mean (thesis 6.2.3 / 7.1).
- WeightedDistanceClassifier: the modified distance of thesis eq. 7.1, each coefficient weighted;
  weights "model" (1/variance of the model = 1, the coefficients being in sigmas) or "learned"
  (1 / pooled within-person variance from the enrolment).
- SVMClassifier: one-versus-all SVMs, winner takes all by decision value (thesis 7.3), with
  linear, quadratic or polynomial (cubic) kernels.
`class_scores` (n, n_classes) is "higher is more like this person" for all three (negative distances for
the distance classifiers), which is what the open-set threshold is set on.
"""
from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator, ClassifierMixin
from sklearn.utils.validation import check_is_fitted, validate_data


def _sklearn_decision(scores):
    """scikit-learn's convention: one column per class, but a single one for two classes."""
    return scores[:, 1] - scores[:, 0] if scores.shape[1] == 2 else scores


class _CentroidClassifier(ClassifierMixin, BaseEstimator):
    def _weights(self, X, y):
        return np.ones(X.shape[1])

    def fit(self, X, y):
        from sklearn.utils.multiclass import check_classification_targets

        X, y = validate_data(self, X, y)
        check_classification_targets(y)
        self.classes_, codes = np.unique(y, return_inverse=True)
        self.centroids_ = np.stack([X[codes == i].mean(axis=0) for i in range(len(self.classes_))])
        self.weights_ = self._weights(X, codes)
        return self

    def class_scores(self, X):
        """(n, n_classes): minus the (weighted) distance to each person's mean."""
        check_is_fitted(self)
        X = validate_data(self, X, reset=False)
        d = ((X[:, None, :] - self.centroids_[None]) ** 2 * self.weights_).sum(axis=2)
        return -np.sqrt(d)

    def decision_function(self, X):
        return _sklearn_decision(self.class_scores(X))

    def predict(self, X):
        scores = self.class_scores(X)
        return self.classes_[np.argmax(scores, axis=1)]


class MinimumDistanceClassifier(_CentroidClassifier):
    """Nearest class mean in Euclidean distance (coefficients are in sigmas already)."""

    def __init__(self):
        pass


class WeightedDistanceClassifier(_CentroidClassifier):
    """Nearest class mean with per-coefficient weights (thesis eq. 7.1).

    weights : "learned" (default) = 1 / pooled within-person variance of each coefficient, so
        that coefficients a person cannot hold steady across scans count less; "model" = 1.
    """

    def __init__(self, *, weights: str = "learned"):
        self.weights = weights

    def _weights(self, X, codes):
        if self.weights == "model":
            return np.ones(X.shape[1])
        if self.weights != "learned":
            raise ValueError(f"weights must be 'learned' or 'model', got {self.weights!r}")
        residual = X - np.stack([X[codes == c].mean(axis=0) for c in range(codes.max() + 1)])[codes]
        dof = max(len(X) - (codes.max() + 1), 1)
        var = (residual ** 2).sum(axis=0) / dof
        var = np.where(var > 0, var, np.median(var[var > 0]) if (var > 0).any() else 1.0)
        return 1.0 / (var + 1e-3)


KERNELS = {"linear": {"kernel": "linear"},
           "quadratic": {"kernel": "poly", "degree": 2, "coef0": 1.0},
           "polynomial": {"kernel": "poly", "degree": 3, "coef0": 1.0}}


class SVMClassifier(ClassifierMixin, BaseEstimator):
    """One-versus-all SVMs, winner takes all by decision value (thesis 7.3)."""

    def __init__(self, *, kernel: str = "polynomial", C: float = 10.0):
        self.kernel = kernel
        self.C = C

    def fit(self, X, y):
        from sklearn.multiclass import OneVsRestClassifier
        from sklearn.svm import SVC

        if self.kernel not in KERNELS:
            raise ValueError(f"kernel must be one of {sorted(KERNELS)}, got {self.kernel!r}")
        X, y = validate_data(self, X, y)
        self.classes_ = np.unique(y)
        svc = SVC(C=self.C, gamma="scale", **KERNELS[self.kernel])
        if len(self.classes_) == 1:
            self.single_ = True
            self.estimator_ = None
            return self
        self.single_ = False
        self.estimator_ = OneVsRestClassifier(svc).fit(X, y)
        return self

    def class_scores(self, X):
        """(n, n_classes): each one-versus-all SVM's decision value."""
        check_is_fitted(self)
        X = validate_data(self, X, reset=False)
        if self.single_:
            return np.zeros((len(X), 1))
        scores = self.estimator_.decision_function(X)
        return scores if scores.ndim == 2 else np.stack([-scores, scores], axis=1)

    def decision_function(self, X):
        return _sklearn_decision(self.class_scores(X))

    def predict(self, X):
        scores = self.class_scores(X)
        return self.classes_[np.argmax(scores, axis=1)]


CLASSIFIERS = {
    "min-distance": lambda: MinimumDistanceClassifier(),
    "weighted": lambda: WeightedDistanceClassifier(weights="learned"),
    "svm-linear": lambda: SVMClassifier(kernel="linear"),
    "svm-quadratic": lambda: SVMClassifier(kernel="quadratic"),
    "svm": lambda: SVMClassifier(kernel="polynomial"),
}
DEFAULT_CLASSIFIER = "svm-linear"  # best in `pointface evaluate`: see BENCHMARKS.md


def make_classifier(name: str):
    try:
        return CLASSIFIERS[name]()
    except KeyError:
        raise ValueError(f"unknown classifier {name!r}; choose from {', '.join(CLASSIFIERS)}") from None
