"""
Reference signals for the chained outputs: the kinds, the chaotic system, the keyed patrol.

The public surface; :mod:`~t3mpc_ros.core.references.reference` documents the kinds and
holds :class:`Reference`, :mod:`~t3mpc_ros.core.references.settings` its settings,
:mod:`~t3mpc_ros.core.references.chaotic` the system (62) and
:mod:`~t3mpc_ros.core.references.keyed` the keyed initial condition and horizon.
"""

from t3mpc_ros.core.references.chaotic import (ATTRACTOR_CENTRE, ATTRACTOR_RANGES,
                                               CHAOTIC_FORMS, chaotic_rhs, chaotic_trajectory,
                                               lyapunov_exponent, MAX_CHAOTIC_STEP)
from t3mpc_ros.core.references.keyed import (KEY_BOX, keyed_initial_condition, MAX_KICK,
                                             segment_kick)
from t3mpc_ros.core.references.reference import (horizon_samples, make_reference, Reference,
                                                 smoothstep)
from t3mpc_ros.core.references.settings import REFERENCE_KINDS, ReferenceSettings

__all__ = [
    'ATTRACTOR_CENTRE', 'ATTRACTOR_RANGES', 'CHAOTIC_FORMS', 'chaotic_rhs',
    'chaotic_trajectory', 'horizon_samples', 'KEY_BOX', 'keyed_initial_condition',
    'lyapunov_exponent', 'make_reference', 'MAX_CHAOTIC_STEP', 'MAX_KICK', 'Reference',
    'REFERENCE_KINDS', 'ReferenceSettings', 'segment_kick', 'smoothstep',
]
