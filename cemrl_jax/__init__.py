"""cemrl_jax: CEM-RL and its baselines, fully jitted in JAX on Brax/MJX."""

from cemrl_jax.algos.cem_rl import TrainState
from cemrl_jax.config import Config
from cemrl_jax.core import Trainer
from cemrl_jax.train import make_train, make_trainer

__all__ = ["Config", "TrainState", "Trainer", "make_train", "make_trainer"]
__version__ = "0.1.0"
