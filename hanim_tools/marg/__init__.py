"""MARG sensor processing: raw samples, calibration, QUEST and gyro-aided estimation, simulation.

Conventions: quaternions (w, x, y, z), Hamilton product, sensor-to-earth,
earth frame ENU (x east, y north, z up); units rad/s, m/s², µT.
"""

from hanim_tools.marg.estimators import (
    DEFAULT_ESTIMATOR,
    QuestEstimator,
    QuestParams,
    VQFEstimator,
    VQFParams,
    estimate_orientation,
    make_estimator,
)
from hanim_tools.marg.quest import quest, reference_vectors

__all__ = [
    "estimate_orientation",
    "make_estimator",
    "QuestEstimator",
    "QuestParams",
    "VQFEstimator",
    "VQFParams",
    "DEFAULT_ESTIMATOR",
    "quest",
    "reference_vectors",
]
