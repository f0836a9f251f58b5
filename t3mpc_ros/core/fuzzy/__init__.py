"""
Fuzzy systems (type-1, interval type-2, type-3) and the online estimator of F + d.

The public surface; :mod:`~t3mpc_ros.core.fuzzy.system` documents the systems and holds
:class:`FuzzySystem`, :mod:`~t3mpc_ros.core.fuzzy.settings` its settings,
:mod:`~t3mpc_ros.core.fuzzy.compiled` the compiled basis and
:mod:`~t3mpc_ros.core.fuzzy.estimator` the RLS estimator.
"""

from t3mpc_ros.core.fuzzy.estimator import (EstimatorSettings, EstimatorStep,
                                            identification_target, OnlineEstimator)
from t3mpc_ros.core.fuzzy.settings import FuzzySettings, INPUT_NAMES, KINDS
from t3mpc_ros.core.fuzzy.system import FuzzySystem, membership_grades

__all__ = ('EstimatorSettings', 'EstimatorStep', 'FuzzySettings', 'FuzzySystem',
           'identification_target', 'INPUT_NAMES', 'KINDS', 'membership_grades',
           'OnlineEstimator')
