"""Registration of `fbfm sweep`, `fbfm predict`, `fbfm mechanism` and `fbfm coupling`."""

from fbfm_jax.apps import coupling, mechanism, predict, sweep

COMMANDS = {
    "sweep": (sweep.SweepConfig, sweep.main),
    "predict": (predict.PredictConfig, predict.main),
    "mechanism": (mechanism.MechanismConfig, mechanism.main),
    "coupling": (coupling.CouplingConfig, coupling.main),
}
