"""How the closed loop is integrated: :class:`SolverOptions` and the one ``diffeqsolve`` call.

The defaults and the measurements behind them are in docs/simulation.md ("Solver") and
``benchmarks/README.md``: Bosh3 with a PI step-size controller at rtol 1e-6, atol 1e-8, reverse
mode through ``RecursiveCheckpointAdjoint`` with a checkpoint at every step (up to
:data:`MAX_DEFAULT_CHECKPOINTS`), and a batch solved as one joint ODE. Opt-in:
``SolverOptions(step="fixed", dt=...)``, equal steps of at most ``dt`` with no error control
(docs/simulation.md, "Fixed steps").
"""

from __future__ import annotations

import math
from typing import Any

import diffrax
import equinox as eqx
import jax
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
    - ``step``: ``"adaptive"`` (default: the PID controller above) or ``"fixed"``: equal steps
      of at most ``dt`` minutes (``diffrax.ConstantStepSize``), no error estimate, no rejected
      steps; ``rtol``, ``atol``, ``pcoeff`` and ``icoeff`` are then unused. An explicit solver
      is stable only below its stability limit (Bosh3 on the column: 2.51 / 33.7 ≈ 0.074 min,
      docs/simulation.md, "Fixed steps"). Nothing checks it: above it the solution grows by
      orders of magnitude yet may stay finite, so it is not reported as failed.
    - ``dt``: the fixed step in minutes (with ``step="fixed"`` only). Over [t0, t1] the solve
      takes ``ceil((t1 − t0) / dt)`` equal steps. Fixed steps serve the closed loops without
      jumps, i.e. the training loss (:func:`~distil_jax.batch_objective`); a solve with
      disturbance changes or a cost start (``simulate``, ``simulate_sampled``) refuses them.
    """

    solver: Any = eqx.field(static=True, default_factory=diffrax.Bosh3)
    rtol: float = eqx.field(static=True, default=1e-6)
    atol: float = eqx.field(static=True, default=1e-8)
    pcoeff: float = eqx.field(static=True, default=0.4)
    icoeff: float = eqx.field(static=True, default=0.3)
    max_steps: int | None = eqx.field(static=True, default=None)
    adjoint: Any = eqx.field(static=True, default=None)
    batching: str = eqx.field(static=True, default="joint")
    step: str = eqx.field(static=True, default="adaptive")
    dt: float | None = eqx.field(static=True, default=None)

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
        if self.step not in ("adaptive", "fixed"):
            raise ValueError(f"step must be 'adaptive' or 'fixed'; got {self.step!r}.")
        if self.step == "adaptive" and self.dt is not None:
            raise ValueError(f"dt is the fixed step: give it with step='fixed'; got dt={self.dt}.")
        if self.step == "fixed" and not _positive_finite(self.dt):
            raise ValueError(f"step='fixed' needs a finite dt > 0 (minutes); got dt={self.dt!r}.")


def _positive_finite(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) and x > 0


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
    the step size chosen by ``controller``, never raising (callers read ``sol.result``).

    With ``opts.step == "fixed"`` the step size is ``diffrax.ConstantStepSize`` instead: over a
    concrete [t0, t1] the steps are ``(t1 − t0) / n`` with ``n = ceil((t1 − t0) / opts.dt)``
    and ``max_steps`` is ``n``, so the adjoint has one checkpoint per step and no unused slot;
    over a traced interval the steps are ``opts.dt`` within ``max_steps``. **Raises**
    ValueError for fixed steps if ``controller`` clips at jumps (``jump_ts``): a fixed step does
    not stop at a disturbance change."""
    dt0 = None
    if opts.step == "fixed":
        controller, dt0, max_steps = _fixed_steps(controller, t0, t1, opts.dt, max_steps)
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
        dt0=dt0,
        y0=y0,
        args=args,
        saveat=saveat,
        stepsize_controller=controller,
        max_steps=max_steps,
        adjoint=adjoint,
        throw=False,
    )


def _fixed_steps(controller, t0, t1, dt: float, max_steps: int):
    # (controller, dt0, max_steps) of a fixed-step solve (solve's doc). diffrax clips steps at
    # jumps only for adaptive controllers, and a fixed step across a jump would lose the
    # solver's order there unseen: such solves are refused.
    if getattr(controller, "jump_ts", None) is not None:
        raise ValueError(
            "step='fixed' solves closed loops without jumps only (the training loss: "
            "batch_objective, trajectory_objective); this one has disturbance changes or a cost "
            "start: use step='adaptive'."
        )
    try:
        span = float(t1) - float(t0)
    except (TypeError, jax.errors.ConcretizationTypeError):  # traced interval
        return diffrax.ConstantStepSize(), dt, max_steps
    n = max(1, math.ceil(span / dt * (1 - 1e-12)))
    return diffrax.ConstantStepSize(), span / n, n
