"""Recognition: the gallery store, the thesis's classifiers and open-set identification."""
from .classifiers import (CLASSIFIERS, DEFAULT_CLASSIFIER, MinimumDistanceClassifier, SVMClassifier,
                          WeightedDistanceClassifier, WhitenedDistanceClassifier, make_classifier)
from ..safeio import file_sha256
from .gallery import Gallery, default_path
from .openset import DEFAULT_FRR, Identifier, Match

__all__ = ["CLASSIFIERS", "DEFAULT_CLASSIFIER", "MinimumDistanceClassifier", "SVMClassifier",
           "WeightedDistanceClassifier", "WhitenedDistanceClassifier", "make_classifier", "Gallery",
           "default_path", "file_sha256", "DEFAULT_FRR", "Identifier", "Match"]
