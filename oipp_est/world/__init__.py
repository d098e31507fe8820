"""Flying-object simulator: catalogue, force models, batched RK4, throw sampler, mocap sensor.

Main entry points: :func:`simulate` (truth + measurement of named objects),
:func:`simulate_truth` / :func:`measure_truth` (the two halves, to re-measure the same flights),
:func:`oipp_est.world.builtin.load_builtin` (the built-in dataset "sim").
"""

from oipp_est.world.catalogue import CATALOGUE, SEEN_OBJECTS, SIMILAR, UNSEEN_OBJECTS, ObjectSpec
from oipp_est.world.integrate import IntegratorConfig
from oipp_est.world.sampler import ThrowConfig
from oipp_est.world.sensor import SensorConfig, measure
from oipp_est.world.simulation import TruthFlights, WorldConfig, measure_truth, simulate, simulate_truth

__all__ = [
    "CATALOGUE", "SEEN_OBJECTS", "SIMILAR", "UNSEEN_OBJECTS", "ObjectSpec", "IntegratorConfig", "ThrowConfig",
    "SensorConfig", "measure", "TruthFlights", "WorldConfig", "measure_truth", "simulate", "simulate_truth",
]
