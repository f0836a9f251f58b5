"""
Simulated plants: the chained-form robot, the paper's three-input model, a unicycle.

The public surface; :mod:`~t3mpc_ros.core.plants.plant` documents the plants and holds them,
:mod:`~t3mpc_ros.core.plants.unknown` the unknown F(z) and d(t),
:mod:`~t3mpc_ros.core.plants.maps` the unicycle <-> chained maps and the drive limits.
"""

from t3mpc_ros.core.plants.maps import (chained_to_unicycle_inputs, DriveLimiter,
                                        unicycle_to_chained, unicycle_to_chained_inputs)
from t3mpc_ros.core.plants.plant import (ChainedPlant, make_plant, PaperPlant, Plant,
                                         PLANT_MODELS, PlantSettings, PlantStep, UnicyclePlant)
from t3mpc_ros.core.plants.unknown import (Disturbance, DisturbanceSettings, Term, TERM_KINDS,
                                           UnknownDynamics, UnknownDynamicsSettings)

__all__ = ['ChainedPlant', 'chained_to_unicycle_inputs', 'Disturbance', 'DisturbanceSettings',
           'DriveLimiter', 'make_plant', 'PaperPlant', 'Plant', 'PLANT_MODELS', 'PlantSettings',
           'PlantStep', 'Term', 'TERM_KINDS', 'unicycle_to_chained',
           'unicycle_to_chained_inputs', 'UnicyclePlant', 'UnknownDynamics',
           'UnknownDynamicsSettings']
