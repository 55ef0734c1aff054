"""Recognition: the gallery store, the thesis's classifiers and open-set rejection."""
from .classifiers import (CLASSIFIERS, DEFAULT_CLASSIFIER, MinimumDistanceClassifier, SVMClassifier,
                          WeightedDistanceClassifier, make_classifier)
from .gallery import Gallery, default_path, file_sha256
from .openset import DEFAULT_FRR, Match, calibrate_threshold, identify

__all__ = ["CLASSIFIERS", "DEFAULT_CLASSIFIER", "MinimumDistanceClassifier", "SVMClassifier",
           "WeightedDistanceClassifier", "make_classifier", "Gallery", "default_path",
           "file_sha256", "DEFAULT_FRR", "Match", "calibrate_threshold", "identify"]
