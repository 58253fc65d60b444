"""How the closed loop is integrated: :class:`SolverOptions` and the one ``diffeqsolve`` call.

The defaults and the measurements behind them are in docs/simulation.md ("Solver") and
``benchmarks/README.md``: Bosh3 with a PI step-size controller at rtol 1e-6, atol 1e-8, reverse
mode through ``RecursiveCheckpointAdjoint`` with a checkpoint at every step (up to
:data:`MAX_DEFAULT_CHECKPOINTS`), and a batch solved as one joint ODE.
"""

from __future__ import annotations

import math
from typing import Any

import diffrax
import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

__all__ = [
    "COST_START",
    "MAX_DEFAULT_CHECKPOINTS",
    "SolverOptions",
    "default_max_steps",
    "pid_controller",
    "solve",
    "step_controller",
]

#: Minutes from which the cumulative objective is accumulated by default: the start of the
#: disturbance sequence (docs/model.md "Objective"); the start-up before it is not operation.
COST_START = 15.0

#: Largest number of checkpoints of the default adjoint: a solve is differentiated with
#: ``RecursiveCheckpointAdjoint(checkpoints=min(max_steps, MAX_DEFAULT_CHECKPOINTS))``, so every
#: step of a training trajectory is a checkpoint and reverse mode recomputes nothing. Memory:
#: about two state-sized buffers per checkpoint.
MAX_DEFAULT_CHECKPOINTS = 1024


class SolverOptions(eqx.Module):
    """How the closed loop is integrated (all static: changing them recompiles).

    **Arguments:**

    - ``solver``: any diffrax ODE solver (default ``diffrax.Bosh3()``).
    - ``rtol``, ``atol``: the step-size controller's tolerances.
    - ``pcoeff``, ``icoeff``: its proportional and integral coefficients (default 0.4/0.3, a PI
      controller for mildly stiff problems).
    - ``max_steps``: None → :func:`default_max_steps` of the horizon.
    - ``adjoint``: the diffrax adjoint used when differentiating (None →
      ``RecursiveCheckpointAdjoint`` with a checkpoint at every step up to
      :data:`MAX_DEFAULT_CHECKPOINTS`).
    - ``batching``: how a batch of trajectories is solved. ``"joint"`` (default): ONE ODE whose
      state holds the members as columns, one step size for all, a step accepted only if every
      member meets the tolerances; member results equal their single solves to the tolerance,
      and one failing member fails the batch. ``"vmap"``: ``jax.vmap`` over whole solves, each
      member with its own steps and failures per member (slower).
    """

    solver: Any = eqx.field(static=True, default_factory=diffrax.Bosh3)
    rtol: float = eqx.field(static=True, default=1e-6)
    atol: float = eqx.field(static=True, default=1e-8)
    pcoeff: float = eqx.field(static=True, default=0.4)
    icoeff: float = eqx.field(static=True, default=0.3)
    max_steps: int | None = eqx.field(static=True, default=None)
    adjoint: Any = eqx.field(static=True, default=None)
    batching: str = eqx.field(static=True, default="joint")

    def __check_init__(self):
        if self.batching not in ("joint", "vmap"):
            raise ValueError(f"batching must be 'joint' or 'vmap'; got {self.batching!r}.")
        if not (self.rtol > 0 and self.atol > 0):
            raise ValueError(f"rtol and atol must be > 0; got {self.rtol}, {self.atol}.")
        if not (self.pcoeff >= 0 and self.icoeff > 0):
            raise ValueError(
                f"pcoeff must be >= 0 and icoeff > 0; got {self.pcoeff}, {self.icoeff}."
            )
        if self.max_steps is not None and (
            not isinstance(self.max_steps, int) or self.max_steps <= 0
        ):
            raise ValueError(f"max_steps must be a positive integer or None; got {self.max_steps}.")


def default_max_steps(duration: float) -> int:
    """Step budget for a solve over ``duration`` minutes: 64 + 40 per minute (about 2.7× what
    the default solver takes on the column)."""
    return 64 + int(math.ceil(40.0 * float(duration)))


def _joint_norm(scaled_error: Float[Array, "k B"]) -> Float[Array, ""]:
    # Error norm of a joint batch (members as columns): the largest member RMS norm; a
    # non-finite member counts as infinite (the step is rejected and shrunk).
    member = jnp.sqrt(jnp.mean(scaled_error**2, axis=0))
    return jnp.max(jnp.where(jnp.isfinite(member), member, jnp.inf))


def pid_controller(opts: SolverOptions, joint: bool = False) -> diffrax.PIDController:
    """The PID step-size controller of ``opts`` (with the joint-batch norm if ``joint``)."""
    kw = dict(rtol=opts.rtol, atol=opts.atol, pcoeff=opts.pcoeff, icoeff=opts.icoeff)
    if joint:
        kw["norm"] = _joint_norm
    return diffrax.PIDController(**kw)


def step_controller(jump_times, cost_start, opts: SolverOptions, joint: bool = False):
    """The PID controller, clipped at the disturbances' jumps and at ``cost_start`` (given to
    diffrax as ``jump_ts``: the solver steps up to each discontinuity instead of rejecting steps
    to locate it)."""
    jumps = [jump_times]
    if cost_start is not None and not (
        isinstance(cost_start, float) and not math.isfinite(cost_start)
    ):
        jumps.append(jnp.reshape(jnp.asarray(cost_start, jnp.float64), (1,)))
    jump_ts = jnp.concatenate(jumps)
    pid = pid_controller(opts, joint)
    if jump_ts.shape[0] == 0:
        return pid
    return diffrax.ClipStepSizeController(pid, jump_ts=jump_ts)


def solve(term, y0, args, t0, t1, saveat, controller, opts: SolverOptions, max_steps: int):
    """The one ``diffeqsolve`` call of every closed-loop form: the options' solver and adjoint,
    the step size chosen by ``controller``, never raising (callers read ``sol.result``)."""
    adjoint = opts.adjoint
    if adjoint is None:
        adjoint = diffrax.RecursiveCheckpointAdjoint(
            checkpoints=min(max_steps, MAX_DEFAULT_CHECKPOINTS)
        )
    return diffrax.diffeqsolve(
        term,
        opts.solver,
        t0=t0,
        t1=t1,
        dt0=None,
        y0=y0,
        args=args,
        saveat=saveat,
        stepsize_controller=controller,
        max_steps=max_steps,
        adjoint=adjoint,
        throw=False,
    )
