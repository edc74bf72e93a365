"""Former home of inference and evaluation with a trained network; old imports keep working.

The functions live in :mod:`~logosp.evaluation.predict` (checkpoint rebuild, prediction),
:mod:`~logosp.evaluation.evaluate` (Hungarian-matched metrics over a split),
:mod:`~logosp.evaluation.cross_dataset` (centroids from another dataset's features) and
:mod:`~logosp.evaluation.patterns` (global-pattern plots).
"""

from logosp.evaluation.cross_dataset import centroids_from_features, superpoint_features
from logosp.evaluation.evaluate import evaluate_store
from logosp.evaluation.patterns import plot_store_patterns
from logosp.evaluation.predict import checkpoint_digest, load_trained, predict_labels, predict_store

__all__ = [
    "centroids_from_features",
    "checkpoint_digest",
    "evaluate_store",
    "load_trained",
    "plot_store_patterns",
    "predict_labels",
    "predict_store",
    "superpoint_features",
]
