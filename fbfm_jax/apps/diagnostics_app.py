"""Registration of `fbfm sweep`, `fbfm predict` and `fbfm mechanism`."""

from fbfm_jax.apps import mechanism, predict, sweep

COMMANDS = {
    "sweep": (sweep.SweepConfig, sweep.main),
    "predict": (predict.PredictConfig, predict.main),
    "mechanism": (mechanism.MechanismConfig, mechanism.main),
}
