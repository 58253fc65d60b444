"""The closed loop: a plant under a controller, solved with diffrax (paper §3, §5.2.2).

* :mod:`.options`: :class:`SolverOptions` and the one ``diffeqsolve`` call;
* :mod:`.vector_field`: the plant, its running costs and the policy's own states as one ODE;
* :mod:`.continuous`: the policy inside the vector field (what training differentiates);
* :mod:`.sampled`: the controller sampled every ``dt`` and its output held (policies and the
  NMPC alike).
"""

from .continuous import ClosedLoopSolution as ClosedLoopSolution
from .continuous import batch_objective as batch_objective
from .continuous import simulate as simulate
from .continuous import simulate_batch as simulate_batch
from .continuous import trajectory_objective as trajectory_objective
from .options import COST_START as COST_START
from .options import MAX_DEFAULT_CHECKPOINTS as MAX_DEFAULT_CHECKPOINTS
from .options import SolverOptions as SolverOptions
from .options import default_max_steps as default_max_steps
from .sampled import SampledResult as SampledResult
from .sampled import sample_times as sample_times
from .sampled import simulate_sampled as simulate_sampled
from .vector_field import plant_vector_field as plant_vector_field

__all__ = [
    "COST_START",
    "ClosedLoopSolution",
    "MAX_DEFAULT_CHECKPOINTS",
    "SampledResult",
    "SolverOptions",
    "batch_objective",
    "default_max_steps",
    "plant_vector_field",
    "sample_times",
    "simulate",
    "simulate_batch",
    "simulate_sampled",
    "trajectory_objective",
]
