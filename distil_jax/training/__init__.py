"""Optimise-and-learn training of output-feedback policies (paper §3, §5.2.2; docs/training.md).

Each iteration samples n_s closed-loop trajectories and takes one RMSProp step on the sampled
objective plus, for κ_reg, the elastic net. The package, by concern:

- :mod:`~distil_jax.training.config`: :class:`TrainingConfig`, its :class:`Phase` list, presets;
- :mod:`~distil_jax.training.data`: the sets sampled from and the minibatch draw;
- :mod:`~distil_jax.training.step`: the loss, the guarded optax update, :func:`make_step`;
- :mod:`~distil_jax.training.selection`: κ_reg's measurement selection and restricted policy;
- :mod:`~distil_jax.training.checkpoint`: the checkpoint file;
- :mod:`~distil_jax.training.loop`: :func:`train`, phases composed into a procedure.
"""

from .checkpoint import CHECKPOINT_MAGIC as CHECKPOINT_MAGIC
from .checkpoint import checkpoint_progress as checkpoint_progress
from .config import OBJECTIVES as OBJECTIVES
from .config import PRESETS as PRESETS
from .config import Phase as Phase
from .config import TrainingConfig as TrainingConfig
from .config import learning_rate_at as learning_rate_at
from .config import preset as preset
from .data import TrainingData as TrainingData
from .data import disturbance_levels as disturbance_levels
from .data import make_training_data as make_training_data
from .data import open_loop_states as open_loop_states
from .data import sample_batch as sample_batch
from .loop import TrainingResult as TrainingResult
from .loop import initial_policy as initial_policy
from .loop import train as train
from .selection import restrict as restrict
from .selection import selected_inputs as selected_inputs
from .step import _TRACE_COUNT as _TRACE_COUNT
from .step import LossSpec as LossSpec
from .step import TrainState as TrainState
from .step import elastic_net as elastic_net
from .step import evaluate as evaluate
from .step import loss as loss
from .step import make_optimizer as make_optimizer
from .step import make_step as make_step
from .step import train_step as train_step

__all__ = [
    "OBJECTIVES",
    "PRESETS",
    "CHECKPOINT_MAGIC",
    "LossSpec",
    "Phase",
    "TrainingConfig",
    "TrainingData",
    "TrainingResult",
    "TrainState",
    "checkpoint_progress",
    "disturbance_levels",
    "elastic_net",
    "evaluate",
    "initial_policy",
    "learning_rate_at",
    "loss",
    "make_optimizer",
    "make_step",
    "make_training_data",
    "open_loop_states",
    "preset",
    "restrict",
    "sample_batch",
    "selected_inputs",
    "train",
    "train_step",
]
