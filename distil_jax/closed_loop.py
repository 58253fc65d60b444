"""The closed loop: the column under a policy, solved with diffrax (paper §3, §5.2.2; SPEC §2–§3).

Two forms share one plant vector field (:func:`plant_vector_field`), the column's balances
augmented with two running costs:

    d/dt [z, J, J_c] = [f(z, u, d), l(z, u), l(z, u)·1(t ≥ t_c)]

where ``J`` is the objective from the start of the run and ``J_c`` the "cumulative objective" of
SPEC §2, accumulated from ``cost_start`` (15 min, the start of the disturbance sequence; the
start-up from the equimolar state is excluded).

* **Continuous** (:func:`simulate`, :func:`simulate_batch`, :func:`trajectory_objective`): the
  policy sits inside the vector field, ``u(t) = g ∘ κ(y(z(t), d(t)) + η)``. This is the
  optimise-and-learn closed loop that training differentiates through (reverse mode,
  ``RecursiveCheckpointAdjoint``). The measurement noise η is drawn once per trajectory and held
  (a constant bias, paper §3.1); ``g`` is the multiplicative input (gain) error of SPEC §8 (1 by
  default); the objective uses the applied inputs ``g ∘ κ``.
* **Sampled-data** (:func:`simulate_sampled`): the controller is evaluated every ``dt`` (30 s) and
  its output held over the interval — for a JAX policy in a jitted ``lax.scan`` over samples, for
  any Python :class:`~distil_jax.controllers.SampledController` (the NMPC) in a Python loop over
  samples calling one jitted single-interval solve.

Disturbances are piecewise constant (:class:`~distil_jax.disturbances.DisturbanceSequence`);
their change times, and ``cost_start``, are given to the step-size controller as ``jump_ts``
(``diffrax.ClipStepSizeController``) so the solver steps up to just before and restarts just after
each discontinuity instead of rejecting steps to locate it.

Solver defaults (measured with ``benchmarks/bench_solvers.py``, table in
``benchmarks/RESULTS.md``): Bosh3 (the 3(2) Bogacki–Shampine pair) with a PI step-size controller
(pcoeff 0.4, icoeff 0.3) at rtol 1e-6, atol 1e-8. The fastest liquid mode (≈ −33 min⁻¹) holds every
explicit solver to steps of ≈ 0.06–0.1 min almost whatever the tolerance, so the cheapest
evaluations per unit of time win: Bosh3 takes ≈ 310 steps of 3 evaluations for 20 min where Tsit5
takes ≈ 210 of 6 (Tsit5's larger steps do not make up for twice the evaluations). Gradient of one
trajectory over 20 min in the two latest committed suite runs (2026-12-16 03:47, and in brackets
03:16; medians of 3 calls, so expect ±30 %, more under load): Bosh3 15.1 ms [16.7], Tsit5 18.7
[24.7], Dopri5 19.5 [15.5], Kvaerno5 52.0 [58.7], Kvaerno3 189 [98.1] (implicit solvers take far
fewer steps but each costs Newton iterations with the policy inside the Jacobian) — for one
trajectory the explicit pairs are within the noise of each other (the 03:16 run's Tsit5 row is its
outlier: the same pair at the tighter reference tolerances took 15.6 ms in that run). For a
minibatch of 64, what training solves: Bosh3 157 ms [151] vs Tsit5 200 [220], and in in-process
A/Bs with alternating calls (the steadier measure) Tsit5 ran at 0.84 (one core) and 0.91 (two
cores) of Bosh3's speed; the 64 trajectories of the 557-minute test sequence (the set-up of
``benchmarks/bench_forward.py``) 0.78 s vs 0.97 s in one side-by-side run. Bosh3 is chosen for the
training horizon. At 200 min the choices are within the machine's noise of each other (Bosh3 352 ms
[171], Tsit5 260 [170], Kvaerno3 174 [207]; earlier runs ranked them differently; Bosh3's ≈ 2850
steps exceed the 1024 default checkpoints there, so part of the solve is recomputed), so for long
horizons Tsit5 or Kvaerno3 are as good a choice. Bosh3's gradients agree with a Tsit5 1e-8/1e-10
reference to 5e-8 (Tsit5's to 6e-9) and the objective to ≈ 1e-7, well inside the tolerance;
second-order pairs (Heun, Midpoint, Ralston) are accuracy-limited and ran out of steps. For much
tighter tolerances pass a higher-order pair (``SolverOptions(solver=diffrax.Tsit5(), rtol=1e-10,
...)``, as the tests' references do). The PI controller kept the rejected steps at ≈ 5 % where
diffrax's default I controller rejected ≈ 20 % (measured with Tsit5). Any diffrax solver can be
passed through :class:`SolverOptions`. ``RecursiveCheckpointAdjoint`` (exact gradients of the
discretised solve; BacksolveAdjoint's differed from them by 100 % here) with a checkpoint at every
step (up to :data:`MAX_DEFAULT_CHECKPOINTS`) is the default adjoint. ``max_steps`` defaults to ``64
+ 40·(t1 − t0)`` (≈ 2.7× the default solver's step count).

Batching (:class:`SolverOptions` ``batching``). A batch — the training minibatch,
:func:`simulate_batch`'s members — is by default ONE ODE whose state holds the members as
columns, ``(2n+2, B)``, with one step size for all, accepted only when every member meets the
tolerances (error norm = the largest member RMS norm). Its vector field evaluates all members in
one pass with the members along the last axis (:meth:`Column.rhs_batch`,
:meth:`~distil_jax.policy.AbstractPolicy.batch`): the balances' stage shifts then move whole rows
of B values and the policy's layers are plain matrix products; the same vector field as a
``jax.vmap`` over member rows took 1.4–1.6× the time (forward 41 → 25 ms, gradient 240 → 176 ms
for a minibatch of 64 over 20 min in one run). The
alternative, ``"vmap"``, vmaps whole solves, each member with its own steps. Measured on one
gradient of a minibatch-64 training loss (20 min, 2 cores; ``benchmarks/bench_solvers.py``, the
two latest committed runs as above): joint 157 ms [151], vmap 358 ms [401] (forward 31.7 [30.9]
vs 41.4 [41.6] ms), because a vmapped
adaptive loop runs
all members' bookkeeping (step-size control, checkpoint writes at per-member indices) masked until
the slowest member finishes, whereas the members here take nearly the same steps anyway (the
fastest liquid mode sets them). The price: member results equal their single solves to the
tolerance, not to round-off, and one failing member fails the batch. A batch of one is a plain
solve in both modes.

Failures are never silent: every solve runs with ``throw=False`` and the result is read; a
trajectory is ``ok`` only if diffrax reports success *and* every saved value is finite. The
Python entry points raise :class:`~distil_jax.errors.SolverFailure` naming the failed batch
members unless ``throw=False``, in which case the ``ok`` flags are returned per member.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from . import _numerics  # noqa: F401  (float64)
from ._numerics import is_concrete
from .column import Column
from .disturbances import DisturbanceSequence, check_disturbance_values
from .errors import SolverFailure
from .policy import AbstractPolicy

__all__ = [
    "COST_START",
    "ClosedLoopSolution",
    "SampledResult",
    "batch_objective",
    "SolverOptions",
    "plant_vector_field",
    "simulate",
    "simulate_batch",
    "simulate_sampled",
    "trajectory_objective",
    "default_max_steps",
    "sample_times",
]


# --------------------------------------------------------------------------- solver options
#: Largest number of checkpoints of the default adjoint. By default (``SolverOptions(adjoint=
#: None)``) a solve is differentiated with ``RecursiveCheckpointAdjoint(checkpoints=min(max_steps,
#: MAX_DEFAULT_CHECKPOINTS))``: every step of a 20-minute training trajectory is a checkpoint
#: (``max_steps`` = 864 there), so reverse mode recomputes nothing; longer solves recompute from
#: the checkpoints. Memory ≈ 2 × B × (2n + 2) float64 per checkpoint, the state and Bosh3's
#: first-same-as-last derivative (≈ 46 MB at B = 64 and 864 checkpoints for the 25-stage column:
#: two such buffers in the compiled step, and 11 420 pages faulted in per minibatch-64 step).
#: Measured on one minibatch-64 gradient (Bosh3, 20 min, ≈ 325 steps;
#: ``benchmarks/bench_solvers.py``, the two latest committed runs as in the module doc):
#: checkpoint at every step 154 ms [276], 256 checkpoints 169 ms [222], diffrax's default
#: √(2·max_steps) ≈ 42 checkpoints 201 ms [234]; one trajectory 19.6 ms [13.3] against 17.6 ms
#: [23.3] with 256 (within that noise).
#: Minutes from which the objective is accumulated by default: the start of the disturbance
#: sequence (SPEC §2, §7); the start-up from the equimolar state before it is not operation.
COST_START = 15.0

MAX_DEFAULT_CHECKPOINTS = 1024


class SolverOptions(eqx.Module):
    """How the closed loop is integrated (all static: changing them recompiles).

    ``solver``: any diffrax ODE solver (default Bosh3, module doc); ``rtol``/``atol``: PID
    tolerances;
    ``pcoeff``/``icoeff``: the step-size controller's proportional and integral coefficients
    (default 0.4/0.3, a PI controller for mildly stiff problems; diffrax's default I
    controller, 0/1, rejected 20 % of Tsit5's steps on the test sequence against 5 %);
    ``max_steps``: None → :func:`default_max_steps` of the horizon; ``adjoint``: diffrax adjoint
    used when differentiating (None → ``RecursiveCheckpointAdjoint`` with a checkpoint at every
    step up to :data:`MAX_DEFAULT_CHECKPOINTS`).

    ``batching`` — how a batch of trajectories is solved (module doc, "Batching"):

    * ``"joint"`` (default): the batch is ONE ODE of state (2n+2, B) (one member per column,
      evaluated together), one step size for all of them, accepted only if *every*
      member meets the tolerances (the error norm is the largest of the members' RMS norms).
      Each member is therefore integrated at least as accurately as on its own, but its result
      equals its single simulation only to the solver tolerance, and one member that cannot be
      integrated (non-finite values, too many steps) fails the solve of the whole batch.
    * ``"vmap"``: ``jax.vmap`` over whole solves, every member with its own steps; member b's
      result equals ``simulate`` of member b closely (rtol 1e-10 over 3 min, tested; the
      vmapped program rounds differently and over 20 min adaptive stepping grew that to 3e-8
      absolute, 5e-7 relative, in one measured case: far inside the tolerance, but not
      round-off), and failures stay per member. Slower
      (the batched loop runs every member's bookkeeping with masks until the slowest finishes).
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
    """Step budget for a solve over ``duration`` minutes: 64 + 40 per minute (see module doc)."""
    return 64 + int(math.ceil(40.0 * float(duration)))


# --------------------------------------------------------------------------- plant vector field
def plant_vector_field(
    column: Column,
    y: Float[Array, "2n+2 ..."],
    u: Float[Array, "2 ..."],
    d: Float[Array, "3 ..."],
    t,
    cost_start,
) -> Float[Array, "2n+2 ..."]:
    """d/dt of the augmented state ``[z, J, J_c]`` at applied inputs ``u`` (module docstring).

    The one plant code path of both the continuous and the sampled-data closed loop. One member:
    ``y`` (2n+2,), ``u`` (2,), ``d`` (3,); B members at once (the joint batch solve): one member
    per column, ``y`` (2n+2, B), ``u`` (2, B), ``d`` (3, B).
    """
    n = column.n_states
    z = y[:n]
    if jnp.ndim(y) == 1:
        cost, dz = column.stage_cost(z, u), column.rhs(z, u, d)
    else:
        cost, dz = column.stage_cost_batch(z, u), column.rhs_batch(z, u, d)
    counted = jnp.where(t >= cost_start, cost, 0.0)
    return jnp.concatenate([dz, jnp.stack([cost, counted])])


def _as_sequence(disturbances, t0, t1) -> DisturbanceSequence:
    if isinstance(disturbances, DisturbanceSequence):
        return disturbances
    d = jnp.asarray(disturbances, dtype=jnp.float64)
    if d.shape != (3,):
        raise ValueError(
            "disturbances must be a DisturbanceSequence or d = [F, zF, qF] of shape (3,); got "
            f"shape {d.shape}."
        )
    check_disturbance_values(d, "disturbances")
    # A constant sequence; its times only need to bracket [t0, t1] (no interior jumps).
    return DisturbanceSequence(jnp.array([0.0, 1.0]), jnp.stack([d, d]))


def _controller(dist: DisturbanceSequence, cost_start, opts: SolverOptions, joint: bool = False):
    jumps = [dist.jump_times]
    if cost_start is not None and not (
        isinstance(cost_start, float) and not math.isfinite(cost_start)
    ):
        jumps.append(jnp.reshape(jnp.asarray(cost_start, jnp.float64), (1,)))
    jump_ts = jnp.concatenate(jumps)
    pid = _pid(opts, joint)
    if jump_ts.shape[0] == 0:
        return pid
    return diffrax.ClipStepSizeController(pid, jump_ts=jump_ts)


def _cost_start(cost_start):
    # None = count from the start: the indicator 1(t >= -inf) is always 1.
    return -math.inf if cost_start is None else float(cost_start)


def _policy_term(column: Column):
    """One trajectory as an ODE, state (2n+2,), with the policy inside the vector field;
    ``args`` = (policy, noise (m,), DisturbanceSequence, gain (2,), cost_start)."""

    def vf(t, y, args):
        policy, noise, dist, gain, cost_start = args
        d = dist(t)
        u = gain * policy(column.measurements(y[: column.n_states], d) + noise)
        return plant_vector_field(column, y, u, d, t, cost_start)

    return diffrax.ODETerm(vf)


def _joint_policy_term(column: Column, d_shared: bool):
    """The batch as one ODE, one member per column: state (2n+2, B), ``args`` = (policy,
    noises (m, B), disturbances, gains (2, B), cost_start); the disturbances are a shared
    DisturbanceSequence (``d_shared``) or constant per-member values (3, B)."""

    def vf(t, Y, args):
        policy, noises, dist, gains, cost_start = args
        z = Y[: column.n_states]
        d = jnp.broadcast_to(dist(t)[:, None], (3, Y.shape[1])) if d_shared else dist
        u = gains * policy.batch(column.measurements_batch(z, d) + noises)
        return plant_vector_field(column, Y, u, d, t, cost_start)

    return diffrax.ODETerm(vf)


def _joint_norm(scaled_error: Float[Array, "k B"]) -> Float[Array, ""]:
    """Error norm of a joint batch (members as columns): the largest member RMS norm; a
    non-finite member counts as infinite (the step is rejected and shrunk, as for one
    trajectory on its own)."""
    member = jnp.sqrt(jnp.mean(scaled_error**2, axis=0))
    return jnp.max(jnp.where(jnp.isfinite(member), member, jnp.inf))


def _pid(opts: SolverOptions, joint: bool = False) -> diffrax.PIDController:
    kw = dict(rtol=opts.rtol, atol=opts.atol, pcoeff=opts.pcoeff, icoeff=opts.icoeff)
    if joint:
        kw["norm"] = _joint_norm
    return diffrax.PIDController(**kw)


def _objective_at_t1(sol, n: int):
    """``(J, ok)`` at the end of a ``SaveAt(t1=True)`` solve of one trajectory, state (2n+2,),
    or of a joint batch, state (2n+2, B) (each member a column)."""
    y1 = sol.ys[-1]
    ok = (sol.result == diffrax.RESULTS.successful) & jnp.all(jnp.isfinite(y1), axis=0)
    return y1[n], ok


def _solve(term, y0, args, t0, t1, saveat, controller, opts: SolverOptions, max_steps):
    """The one ``diffeqsolve`` call of every closed-loop form: the options' solver and adjoint,
    step size chosen by the controller, never raising (callers read ``sol.result``)."""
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
        adjoint=opts.adjoint
        if opts.adjoint is not None
        else diffrax.RecursiveCheckpointAdjoint(
            checkpoints=min(max_steps, MAX_DEFAULT_CHECKPOINTS)
        ),
        throw=False,
    )


def _check_values(column, z0s, noises, gains) -> None:
    """Concrete inputs must be physical before a solve: states (column.check_state_values),
    finite noise, finite positive gains (disturbances: :func:`_as_sequence`, the batched
    branch of :func:`simulate_batch`, and DisturbanceSequence itself). Traced ones pass."""
    column.check_state_values(z0s, "z0")
    if noises is not None and is_concrete(noises) and not np.all(np.isfinite(np.asarray(noises))):
        raise ValueError("noise must be finite.")
    if gains is not None and is_concrete(gains):
        g = np.asarray(gains, dtype=float)
        if not np.all(np.isfinite(g) & (g > 0)):
            raise ValueError(f"gain_error must be finite and > 0 (g ∘ u); got {g.tolist()}.")


def _check_common(column, z0, noise, gain):
    n, m = column.n_states, column.n_measurements
    if jnp.shape(z0) != (n,):
        raise ValueError(f"z0 must have shape ({n},) = [x_1..x_n, M_1..M_n]; got {jnp.shape(z0)}.")
    if noise is not None and jnp.shape(noise) != (m,):
        raise ValueError(
            f"noise must have shape ({m},) (one entry per candidate measurement); got "
            f"{jnp.shape(noise)}."
        )
    if gain is not None and jnp.shape(gain) != (2,):
        raise ValueError(f"gain_error must have shape (2,) = [g_L, g_V]; got {jnp.shape(gain)}.")


def _defaults(column, noise, gain):
    noise = jnp.zeros((column.n_measurements,)) if noise is None else jnp.asarray(noise, float)
    gain = jnp.ones((2,)) if gain is None else jnp.asarray(gain, float)
    return noise, gain


# --------------------------------------------------------------------------- continuous closed loop
class ClosedLoopSolution(eqx.Module):
    """A continuous closed-loop run saved at ``ts`` (leading batch axis for batched runs).

    ``zs`` (T, 2n) states; ``us`` (T, 2) inputs as applied (g ∘ κ) at the saved states; ``ds``
    (T, 3) disturbances; ``objective`` (T,) ∫ l dt from t0; ``cumulative`` (T,) ∫ l dt from
    ``cost_start``; ``result`` the diffrax result; ``ok`` success and all values finite;
    ``num_steps`` accepted + rejected steps.
    """

    ts: Float[Array, " T"]
    zs: Float[Array, "T 2n"]
    us: Float[Array, "T 2"]
    ds: Float[Array, "T 3"]
    objective: Float[Array, " T"]
    cumulative: Float[Array, " T"]
    result: diffrax.RESULTS
    ok: Bool[Array, ""]
    num_steps: Int[Array, ""]

    @property
    def total_objective(self) -> Float[Array, ""]:
        """J = ∫ l dt over the whole run."""
        return self.objective[..., -1]

    @property
    def cumulative_objective(self) -> Float[Array, ""]:
        """∫ l dt from ``cost_start`` to the end (SPEC §2)."""
        return self.cumulative[..., -1]


def _simulate_one(column, policy, z0, noise, gain, dist, ts, t0, cost_start, opts, max_steps):
    args = (policy, noise, dist, gain, _cost_start(cost_start))
    y0 = jnp.concatenate([z0, jnp.zeros(2)])
    sol = _solve(
        _policy_term(column),
        y0,
        args,
        t0,
        ts[-1],
        diffrax.SaveAt(ts=ts),
        _controller(dist, cost_start, opts),
        opts,
        max_steps,
    )
    n = column.n_states
    ys = sol.ys
    zs = ys[:, :n]
    ds = jax.vmap(dist)(ts)
    us = jax.vmap(lambda z, d: gain * policy(column.measurements(z, d) + noise))(zs, ds)
    ok = (sol.result == diffrax.RESULTS.successful) & jnp.all(jnp.isfinite(ys))
    return ClosedLoopSolution(
        ts=ts,
        zs=zs,
        us=us,
        ds=ds,
        objective=ys[:, n],
        cumulative=ys[:, n + 1],
        result=sol.result,
        ok=ok,
        num_steps=sol.stats["num_steps"],
    )


def _simulate_joint(
    column, policy, z0s, noises, gains, dist, d_batched, ts, t0, cost_start, opts, max_steps
):
    """All members in one ODE (``batching="joint"``); returns the batched ClosedLoopSolution."""
    B, n = z0s.shape[0], column.n_states
    shared = not d_batched
    seq = dist if shared else _as_sequence(dist[0], t0, ts[-1])  # jumps: shared sequence only
    sol = _solve(
        _joint_policy_term(column, shared),
        jnp.concatenate([z0s.T, jnp.zeros((2, B))]),
        (policy, noises.T, dist if shared else dist.T, gains.T, _cost_start(cost_start)),
        t0,
        ts[-1],
        diffrax.SaveAt(ts=ts),
        _controller(seq, cost_start, opts, joint=True),
        opts,
        max_steps,
    )
    ys = jnp.transpose(sol.ys, (2, 0, 1))  # (T, 2n+2, B) -> (B, T, 2n+2)
    zs = ys[..., :n]
    if shared:
        ds = jnp.broadcast_to(jax.vmap(dist)(ts), (B, ts.shape[0], 3))
    else:
        ds = jnp.broadcast_to(dist[:, None, :], (B, ts.shape[0], 3))
    inputs = lambda z, d, eta, g: g * policy(column.measurements(z, d) + eta)
    us = jax.vmap(jax.vmap(inputs, in_axes=(0, 0, None, None)))(zs, ds, noises, gains)
    success = sol.result == diffrax.RESULTS.successful
    ok = success & jnp.all(jnp.isfinite(ys), axis=(1, 2))
    return ClosedLoopSolution(
        ts=jnp.broadcast_to(ts, (B, ts.shape[0])),
        zs=zs,
        us=us,
        ds=ds,
        objective=ys[..., n],
        cumulative=ys[..., n + 1],
        result=jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (B,)), sol.result),
        ok=ok,
        num_steps=jnp.broadcast_to(sol.stats["num_steps"], (B,)),
    )


@eqx.filter_jit
def _simulate_batch_jit(
    column, policy, z0s, noises, gains, dist, d_batched, ts, t0, cost_start, opts, max_steps
):
    def one(z0, noise, gain, d):
        dseq = _as_sequence(d, t0, ts[-1]) if d_batched else dist
        return _simulate_one(
            column, policy, z0, noise, gain, dseq, ts, t0, cost_start, opts, max_steps
        )

    if z0s.shape[0] == 1:  # one solve, no batching machinery (either mode)
        d1 = dist[0] if d_batched else None
        return jax.tree_util.tree_map(lambda a: a[None], one(z0s[0], noises[0], gains[0], d1))
    if opts.batching == "joint":
        return _simulate_joint(
            column,
            policy,
            z0s,
            noises,
            gains,
            dist,
            d_batched,
            ts,
            t0,
            cost_start,
            opts,
            max_steps,
        )
    d_in = dist if d_batched else jnp.zeros((z0s.shape[0],))
    return jax.vmap(one)(z0s, noises, gains, d_in)


def _check_time(value, name: str, *, infinite_ok: bool = False) -> float:
    """A time in minutes (float): finite, or also ±inf if ``infinite_ok``; else ValueError."""
    try:
        t = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number of minutes; got {value!r}.") from None
    if math.isnan(t) or not (infinite_ok or math.isfinite(t)):
        raise ValueError(
            f"{name} must be {'a' if infinite_ok else 'a finite'} time in minutes; got {value!r}."
        )
    return t


def _check_cost_start(cost_start):
    """None (count from t0) or a time, ±inf allowed (never / always counted)."""
    return None if cost_start is None else _check_time(cost_start, "cost_start", infinite_ok=True)


def _check_ts(ts, t0):
    ts = jnp.asarray(ts, dtype=jnp.float64)
    if ts.ndim != 1 or ts.shape[0] < 1:
        raise ValueError(f"ts must be a non-empty 1-D array of save times; got shape {ts.shape}.")
    if is_concrete(ts):
        t = np.asarray(ts)
        if not np.all(np.isfinite(t)) or np.any(np.diff(t) < 0) or t[0] < t0 or t[-1] <= t0:
            raise ValueError(
                f"ts must be finite, non-decreasing, within [t0, t_end] and end after t0={t0}; "
                f"got {t[:4]}...{t[-1:]}. (The horizon must be > 0.)"
            )
    return ts


def _raise_failures(ok, result, what: str, joint: bool = False) -> None:
    ok_np = np.atleast_1d(np.asarray(ok))
    if ok_np.all():
        return
    bad = np.flatnonzero(~ok_np)
    res = np.atleast_1d(np.asarray(result._value if hasattr(result, "_value") else result))
    msgs = sorted({_result_message(int(r)) for r in res[bad]})
    hint = ""
    if joint and ok_np.size > 1:
        hint = (
            " With batching='joint' the batch is one solve, so one member that cannot be "
            "integrated fails every member: rerun with SolverOptions(batching='vmap') to see "
            "which members fail."
        )
    raise SolverFailure(
        f"{what}: solve failed for {bad.size} of {ok_np.size} trajectories (batch indices "
        f"{bad[:10].tolist()}{'...' if bad.size > 10 else ''}): {'; '.join(msgs)}.{hint} Pass "
        "throw=False to get per-trajectory `ok` flags instead.",
        reasons=tuple(msgs),
    )


def _result_message(code: int) -> str:
    if code == 0:
        return "non-finite values in the solution (successful solver exit)"
    try:
        return str(diffrax.RESULTS._index_to_message[code])
    except Exception:  # pragma: no cover - equinox internals differ between versions
        return f"diffrax result code {code}"


def simulate(
    column: Column,
    policy: AbstractPolicy,
    z0: Float[Array, " 2n"],
    disturbances: DisturbanceSequence | Float[Array, " 3"],
    ts: Float[Array, " T"],
    *,
    noise: Float[Array, " m"] | None = None,
    gain_error: Float[Array, " 2"] | None = None,
    t0: float = 0.0,
    cost_start: float | None = COST_START,
    options: SolverOptions | None = None,
    throw: bool = True,
) -> ClosedLoopSolution:
    """One continuous closed-loop trajectory from ``z0`` at ``t0``, saved at ``ts`` (minutes).

    ``disturbances``: a :class:`DisturbanceSequence` or a constant d (3,). ``noise``: η (m,) held
    along the trajectory (zeros if None). ``gain_error``: g (2,), applied inputs g ∘ κ. The end of
    the run is ``ts[-1]``. ``cost_start``: where the cumulative objective starts (None = t0).
    Raises SolverFailure if the solve fails and ``throw``.
    """
    sol = simulate_batch(
        column,
        policy,
        jnp.asarray(z0, jnp.float64)[None] if jnp.ndim(z0) == 1 else z0,
        disturbances,
        ts,
        noise=None if noise is None else jnp.asarray(noise, jnp.float64)[None],
        gain_error=gain_error,
        t0=t0,
        cost_start=cost_start,
        options=options,
        throw=throw,
        _single=True,
    )
    return jax.tree_util.tree_map(lambda a: a[0], sol)


def simulate_batch(
    column: Column,
    policy: AbstractPolicy,
    z0s: Float[Array, "B 2n"],
    disturbances: DisturbanceSequence | Float[Array, " 3"] | Float[Array, "B 3"],
    ts: Float[Array, " T"],
    *,
    noise: Float[Array, "B m"] | None = None,
    gain_error: Float[Array, " 2"] | Float[Array, "B 2"] | None = None,
    t0: float = 0.0,
    cost_start: float | None = COST_START,
    options: SolverOptions | None = None,
    throw: bool = True,
    _single: bool = False,
) -> ClosedLoopSolution:
    """B closed-loop trajectories in ONE solve (``options.batching``: one joint ODE by default,
    or a vmap over per-member solves; module doc): member b starts at ``z0s[b]`` with noise
    ``noise[b]`` and constant disturbances ``disturbances[b]`` (if (B, 3); a (3,) or a
    :class:`DisturbanceSequence` is shared). ``gain_error`` (2,) shared or (B, 2).

    Returns a :class:`ClosedLoopSolution` with a leading batch axis and per-member ``ok``.
    Raises SolverFailure naming the failed members if ``throw``.
    """
    opts = SolverOptions() if options is None else options
    z0s = jnp.asarray(z0s, dtype=jnp.float64)
    n, m = column.n_states, column.n_measurements
    if z0s.ndim != 2 or z0s.shape[1] != n or z0s.shape[0] < 1:
        raise ValueError(f"z0s must have shape (B, {n}) with B >= 1; got shape {z0s.shape}.")
    B = z0s.shape[0]
    noises = jnp.zeros((B, m)) if noise is None else jnp.asarray(noise, jnp.float64)
    if noises.shape != (B, m):
        raise ValueError(f"noise must have shape ({B}, {m}); got shape {noises.shape}.")
    gains = jnp.ones((2,)) if gain_error is None else jnp.asarray(gain_error, jnp.float64)
    if gains.shape == (2,):
        gains = jnp.broadcast_to(gains, (B, 2))
    if gains.shape != (B, 2):
        raise ValueError(f"gain_error must have shape (2,) or ({B}, 2); got {gains.shape}.")
    if not isinstance(policy, AbstractPolicy):
        raise TypeError(f"policy must be an AbstractPolicy; got {type(policy).__name__}.")
    _check_values(column, z0s, noises, gains)
    t0 = _check_time(t0, "t0")
    cost_start = _check_cost_start(cost_start)
    ts = _check_ts(ts, t0)
    if isinstance(disturbances, DisturbanceSequence):
        dist, d_batched = disturbances, False
    else:
        d = jnp.asarray(disturbances, jnp.float64)
        if d.shape == (3,):
            dist, d_batched = _as_sequence(d, t0, ts[-1]), False
        elif d.shape == (B, 3):
            check_disturbance_values(d, "disturbances")
            dist, d_batched = d, True
        else:
            raise ValueError(
                f"disturbances must be a DisturbanceSequence, (3,) or ({B}, 3); got {d.shape}."
            )
    t_end = float(ts[-1]) if is_concrete(ts) else None
    max_steps = opts.max_steps
    if max_steps is None:
        if t_end is None:
            raise ValueError("under a trace give options.max_steps explicitly.")
        max_steps = default_max_steps(t_end - t0)
    sol = _simulate_batch_jit(
        column, policy, z0s, noises, gains, dist, d_batched, ts, t0, cost_start, opts, max_steps
    )
    if throw and is_concrete(sol.ok):
        _raise_failures(
            sol.ok,
            sol.result,
            "simulate" if _single else "simulate_batch",
            joint=opts.batching == "joint",
        )
    return sol


def trajectory_objective(
    column: Column,
    policy: AbstractPolicy,
    z0: Float[Array, " 2n"],
    noise: Float[Array, " m"],
    d: Float[Array, " 3"],
    horizon: float,
    *,
    gain_error: Float[Array, " 2"] | None = None,
    options: SolverOptions | None = None,
) -> tuple[Float[Array, ""], Bool[Array, ""]]:
    """J = ∫_0^horizon l dt of one closed-loop trajectory with constant d; returns ``(J, ok)``.

    The training loss of one sample (paper eq. nn-policy-sampled). Pure and jittable: nothing
    is raised; a failed solve gives ``ok = False`` (and the caller must not use J).
    """
    opts = SolverOptions() if options is None else options
    if not horizon > 0:
        raise ValueError(f"the horizon must be > 0 minutes; got {horizon}.")
    _check_common(column, z0, noise, gain_error)
    _check_values(column, z0, noise, gain_error)
    noise, gain = _defaults(column, noise, gain_error)
    max_steps = opts.max_steps or default_max_steps(horizon)
    dist = _as_sequence(d, 0.0, horizon)
    args = (policy, noise, dist, gain, -jnp.inf)
    sol = _solve(
        _policy_term(column),
        jnp.concatenate([jnp.asarray(z0, jnp.float64), jnp.zeros(2)]),
        args,
        0.0,
        float(horizon),
        diffrax.SaveAt(t1=True),
        _pid(opts),
        opts,
        max_steps,
    )
    return _objective_at_t1(sol, column.n_states)


def batch_objective(
    column: Column,
    policy: AbstractPolicy,
    z0s: Float[Array, "B 2n"],
    noises: Float[Array, "B m"],
    ds: Float[Array, "B 3"],
    horizon: float,
    *,
    gain_error: Float[Array, " 2"] | None = None,
    options: SolverOptions | None = None,
) -> tuple[Float[Array, " B"], Bool[Array, " B"]]:
    """J of B closed-loop trajectories (member b: ``z0s[b]``, ``noises[b]``, constant
    ``ds[b]``) over ``horizon`` minutes in one solve; returns ``(J, ok)``, each (B,).

    The training loss's minibatch. ``options.batching`` chooses one joint ODE (default) or a
    ``jax.vmap`` of :func:`trajectory_objective` (see :class:`SolverOptions`); a batch of one is
    a plain single solve either way. Pure and jittable.
    """
    opts = SolverOptions() if options is None else options
    if not horizon > 0:
        raise ValueError(f"the horizon must be > 0 minutes; got {horizon}.")
    n, m = column.n_states, column.n_measurements
    B = jnp.shape(z0s)[0] if jnp.ndim(z0s) == 2 else -1
    if jnp.shape(z0s) != (B, n) or B < 1:
        raise ValueError(f"z0s must have shape (B, {n}) with B >= 1; got {jnp.shape(z0s)}.")
    if jnp.shape(noises) != (B, m) or jnp.shape(ds) != (B, 3):
        raise ValueError(
            f"noises and ds must have shapes ({B}, {m}) and ({B}, 3); got {jnp.shape(noises)} "
            f"and {jnp.shape(ds)}."
        )
    _check_common(column, z0s[0], noises[0], gain_error)
    _check_values(column, z0s, noises, gain_error)
    check_disturbance_values(ds, "ds")

    def one(z0, eta, d):
        return trajectory_objective(
            column, policy, z0, eta, d, horizon, gain_error=gain_error, options=opts
        )

    if B == 1:
        J, ok = one(z0s[0], noises[0], ds[0])
        return J[None], ok[None]
    if opts.batching == "vmap":
        return jax.vmap(one)(z0s, noises, ds)
    _, gain = _defaults(column, None, gain_error)
    sol = _solve(
        _joint_policy_term(column, d_shared=False),
        jnp.concatenate([jnp.asarray(z0s, jnp.float64).T, jnp.zeros((2, B))]),
        (
            policy,
            jnp.asarray(noises, jnp.float64).T,
            jnp.asarray(ds, jnp.float64).T,
            jnp.broadcast_to(gain[:, None], (2, B)),
            -jnp.inf,
        ),
        0.0,
        float(horizon),
        diffrax.SaveAt(t1=True),
        _pid(opts, joint=True),
        opts,
        opts.max_steps or default_max_steps(horizon),
    )
    return _objective_at_t1(sol, n)


# --------------------------------------------------------------------------- sampled-data loop
@dataclasses.dataclass(frozen=True)
class SampledResult:
    """A sampled-data run (NumPy arrays). Row k is time ``t[k]`` (every ``dt``, the last row at
    ``t_end``).

    ``z`` (N+1, 2n) states; ``u`` (N+1, 2) inputs as applied to the plant over [t_k, t_{k+1})
    (after the gain error; the last row is the controller's output at the final state);
    ``u_controller`` the same before the gain error; ``d`` (N+1, 3) disturbances d(t_k);
    ``objective`` (N+1,) ∫_{t0}^{t_k} l dt; ``cumulative`` (N+1,) ∫ l dt from ``cost_start``;
    ``cumulative_objective`` and ``total_objective`` their final values (SPEC §2);
    ``stats``: per-interval ``num_steps``/``num_rejected`` (N,), per-call ``controller_seconds``
    (N+1,) for Python controllers, and ``solve_seconds`` (total wall time).
    """

    t: np.ndarray
    z: np.ndarray
    u: np.ndarray
    u_controller: np.ndarray
    d: np.ndarray
    objective: np.ndarray
    cumulative: np.ndarray
    cumulative_objective: float
    total_objective: float
    stats: dict


def _interval_solve(column, y, u, dist, ta, tb, cost_start, opts, max_steps):
    """The plant over [ta, tb] with the input u held; returns (y(tb), ok, steps, rejected)."""

    # Stages evaluated at exactly t = tb belong to [ta, tb): clamp t so that a disturbance
    # change or the cost start at tb takes effect in the next interval, not this one.
    t_last = jnp.nextafter(jnp.asarray(tb, jnp.float64), -jnp.inf)

    def vf(t, y, args):
        u, dist, cost_start = args
        tc = jnp.clip(t, ta, t_last)
        return plant_vector_field(column, y, u, dist(tc), tc, cost_start)

    sol = _solve(
        diffrax.ODETerm(vf),
        y,
        (u, dist, cost_start),
        ta,
        tb,
        diffrax.SaveAt(t1=True),
        _controller(dist, cost_start, opts),
        opts,
        max_steps,
    )
    y1 = sol.ys[-1]
    ok = (sol.result == diffrax.RESULTS.successful) & jnp.all(jnp.isfinite(y1))
    return y1, ok, sol.stats["num_steps"], sol.stats["num_rejected_steps"]


_interval_solve_jit = eqx.filter_jit(_interval_solve)


@eqx.filter_jit
def _sampled_policy_scan(column, policy, y0, noise, gain, dist, tgrid, cost_start, opts, max_steps):
    n = column.n_states

    def control(y, t):
        d = dist(t)
        u_c = policy(column.measurements(y[:n], d) + noise)
        return u_c, gain * u_c, d

    def body(y, interval):
        ta, tb = interval
        u_c, u, d = control(y, ta)
        y1, ok, steps, rej = _interval_solve(
            column, y, u, dist, ta, tb, cost_start, opts, max_steps
        )
        return y1, (y, u_c, u, d, ok, steps, rej)

    y_end, (ys, u_cs, us, ds, oks, steps, rej) = jax.lax.scan(body, y0, (tgrid[:-1], tgrid[1:]))
    u_c_end, u_end, d_end = control(y_end, tgrid[-1])
    cat = lambda a, b: jnp.concatenate([a, b[None]])
    return (cat(ys, y_end), cat(u_cs, u_c_end), cat(us, u_end), cat(ds, d_end), oks, steps, rej)


def sample_times(t0: float, t_end: float, dt: float) -> np.ndarray:
    """Sample instants t0, t0 + dt, ... and finally t_end (the last interval may be shorter)."""
    n = int(math.ceil((t_end - t0) / dt - 1e-9))
    grid = t0 + dt * np.arange(n + 1, dtype=float)
    grid[-1] = t_end
    return grid


def simulate_sampled(
    column: Column,
    controller,
    disturbances: DisturbanceSequence | Float[Array, " 3"],
    z0: Float[Array, " 2n"],
    t_end: float | None = None,
    *,
    dt: float = 0.5,
    noise: Float[Array, " m"] | None = None,
    gain_error: Float[Array, " 2"] | None = None,
    t0: float = 0.0,
    cost_start: float | None = COST_START,
    options: SolverOptions | None = None,
    clip_tolerance: float = 1e-6,
    progress: bool = False,
) -> SampledResult:
    """Sampled-data closed loop: the controller's output is held over each ``dt`` (minutes).

    ``controller``: an :class:`~distil_jax.policy.AbstractPolicy` (run in one jitted
    ``lax.scan`` over samples) or any :class:`~distil_jax.controllers.SampledController`
    (``reset()`` once, then ``ctrl(t, z, y, d)`` per sample from Python with the exact state z,
    the noisy candidate measurements y = measurements(z, d) + noise and the current d; each
    interval is one jitted plant solve). ``t_end`` defaults to the sequence's end. ``noise``
    (m,) is a constant bias on y. ``gain_error`` g (2,): the plant receives g ∘ u.

    Python controllers' outputs must be finite with shape (2,) and within the input bounds up to
    ``clip_tolerance`` (then clipped to the bounds; solver round-off of an NMPC). Raises
    SolverFailure (with the time) if a plant solve fails. See :class:`SampledResult`.
    """
    opts = SolverOptions() if options is None else options
    z0 = jnp.asarray(z0, jnp.float64)
    _check_common(column, z0, noise, gain_error)
    _check_values(column, z0, noise, gain_error)
    noise, gain = _defaults(column, noise, gain_error)
    if t_end is None:
        if not isinstance(disturbances, DisturbanceSequence):
            raise ValueError("t_end is required when the disturbances are a constant d.")
        t_end = float(disturbances.t_end)
    t0, t_end, dt = _check_time(t0, "t0"), float(t_end), float(dt)
    cost_start = _check_cost_start(cost_start)
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"the sample time dt must be > 0; got {dt}.")
    if not (math.isfinite(t_end) and t_end > t0):
        raise ValueError(f"t_end must be finite and > t0 = {t0}; got {t_end}.")
    dist = _as_sequence(disturbances, t0, t_end)
    grid = sample_times(t0, t_end, dt)
    max_steps = opts.max_steps or default_max_steps(dt)
    cs = _cost_start(cost_start)
    y0 = jnp.concatenate([z0, jnp.zeros(2)])
    n = column.n_states
    wall = time.perf_counter()

    if isinstance(controller, AbstractPolicy):
        ys, u_cs, us, ds, oks, steps, rej = _sampled_policy_scan(
            column, controller, y0, noise, gain, dist, jnp.asarray(grid), cs, opts, max_steps
        )
        ys, u_cs, us, ds = (np.asarray(a) for a in (ys, u_cs, us, ds))
        oks, steps, rej = np.asarray(oks), np.asarray(steps), np.asarray(rej)
        ctrl_seconds = np.zeros(grid.shape[0])
        if not oks.all():
            k = int(np.flatnonzero(~oks)[0])
            raise SolverFailure(
                f"simulate_sampled: plant solve failed on [{grid[k]:g}, {grid[k + 1]:g}] min "
                f"(and {int((~oks).sum()) - 1} later intervals)."
            )
    else:
        if not (callable(controller) and hasattr(controller, "reset")):
            raise TypeError(
                "controller must be an AbstractPolicy or a SampledController (reset() and "
                f"__call__(t, z, y, d)); got {type(controller).__name__}."
            )
        ys, u_cs, us, ds, ctrl_seconds = _sampled_python_loop(
            column,
            controller,
            y0,
            noise,
            gain,
            dist,
            grid,
            cs,
            opts,
            max_steps,
            clip_tolerance,
            progress,
        )
        steps, rej = ctrl_seconds.pop("steps"), ctrl_seconds.pop("rejected")
        ctrl_seconds = ctrl_seconds["controller"]

    objective, cumulative = ys[:, n], ys[:, n + 1]
    return SampledResult(
        t=grid,
        z=ys[:, :n],
        u=us,
        u_controller=u_cs,
        d=ds,
        objective=objective,
        cumulative=cumulative,
        cumulative_objective=float(cumulative[-1]),
        total_objective=float(objective[-1]),
        stats={
            "num_steps": steps,
            "num_rejected": rej,
            "controller_seconds": ctrl_seconds,
            "solve_seconds": time.perf_counter() - wall,
        },
    )


def _sampled_python_loop(
    column, controller, y0, noise, gain, dist, grid, cs, opts, max_steps, clip_tolerance, progress
):
    n, N = column.n_states, grid.shape[0] - 1
    u_lo, u_hi = np.asarray(column.u_min), np.asarray(column.u_max)
    noise_np, gain_np = np.asarray(noise), np.asarray(gain)
    meas = eqx.filter_jit(lambda col, z, d: col.measurements(z, d))
    ys = np.empty((N + 1, n + 2))
    u_cs, us, ds = np.empty((N + 1, 2)), np.empty((N + 1, 2)), np.empty((N + 1, 3))
    steps, rej = np.zeros(N, dtype=int), np.zeros(N, dtype=int)
    ctrl_s = np.zeros(N + 1)
    controller.reset()
    y = y0
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=N, desc="closed loop", unit="sample")
    try:
        for k in range(N + 1):
            ys[k] = np.asarray(y)
            z = ys[k, :n].copy()
            d = np.asarray(dist(grid[k]))
            y_meas = np.asarray(meas(column, ys[k, :n], d)) + noise_np
            tic = time.perf_counter()
            u = np.asarray(controller(float(grid[k]), z, y_meas, d.copy()), dtype=float)
            ctrl_s[k] = time.perf_counter() - tic
            if u.shape != (2,) or not np.all(np.isfinite(u)):
                raise ValueError(
                    f"controller returned {u!r} at t = {grid[k]:g} min; expected two finite "
                    "inputs [L_T, V_B]."
                )
            if np.any(u < u_lo - clip_tolerance) or np.any(u > u_hi + clip_tolerance):
                raise ValueError(
                    f"controller returned u = {u.tolist()} at t = {grid[k]:g} min, outside the "
                    f"input bounds [{u_lo.tolist()}, {u_hi.tolist()}]."
                )
            u = np.clip(u, u_lo, u_hi)
            u_cs[k], us[k], ds[k] = u, gain_np * u, d
            if k == N:
                break
            y, ok, st, rj = _interval_solve_jit(
                column,
                y,
                jnp.asarray(us[k]),
                dist,
                jnp.asarray(grid[k]),
                jnp.asarray(grid[k + 1]),
                cs,
                opts,
                max_steps,
            )
            steps[k], rej[k] = int(st), int(rj)
            if not bool(ok):
                raise SolverFailure(
                    f"simulate_sampled: plant solve failed on [{grid[k]:g}, {grid[k + 1]:g}] min "
                    f"with u = {us[k].tolist()}."
                )
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return ys, u_cs, us, ds, {"controller": ctrl_s, "steps": steps, "rejected": rej}
