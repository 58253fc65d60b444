"""The continuous closed loop: the policy inside the vector field (paper §3, §5.2.2).

``u(t) = g ∘ κ(h(z(t), d(t)) + η, c(t))``: the optimise-and-learn closed loop that training
differentiates through. :func:`simulate` and :func:`simulate_batch` save trajectories;
:func:`trajectory_objective` and :func:`batch_objective` return the objective only (the training
loss). Failures are never silent: a trajectory is ``ok`` only if diffrax reports success and every
saved value is finite; the Python entry points raise :class:`~distil_jax.SolverFailure` naming the
failed members unless ``throw=False``.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .. import _numerics  # noqa: F401  (float64)
from .._numerics import is_concrete
from ..disturbances import DisturbanceSequence
from ..mismatch import Mismatch, PlantMembers, with_mismatch
from ..plant import AbstractPlant
from ..policy import AbstractPolicy
from . import _checks
from .options import (
    COST_START,
    SolverOptions,
    default_max_steps,
    pid_controller,
    solve,
    step_controller,
)
from .vector_field import joint_policy_term, policy_term

__all__ = [
    "ClosedLoopSolution",
    "batch_objective",
    "simulate",
    "simulate_batch",
    "trajectory_objective",
]


class ClosedLoopSolution(eqx.Module):
    """A continuous closed-loop run saved at ``ts`` (leading batch axis for batched runs).

    ``zs`` (T, n_z) plant states; ``us`` (T, n_u) inputs as applied (g ∘ κ) at the saved states;
    ``ds`` (T, n_d) disturbances; ``cs`` (T, n_c) the policy's own states (n_c = 0 for a static
    policy); ``objective`` (T,) ∫ l dt from t0; ``cumulative`` (T,) ∫ l dt from ``cost_start``;
    ``result`` the diffrax result; ``ok`` success and all values finite; ``num_steps`` accepted +
    rejected steps.
    """

    ts: Float[Array, " T"]
    zs: Float[Array, "T nz"]
    us: Float[Array, "T nu"]
    ds: Float[Array, "T nd"]
    cs: Float[Array, "T nc"]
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
        """∫ l dt from ``cost_start`` to the end (docs/model.md "Objective")."""
        return self.cumulative[..., -1]


def _start(plant: AbstractPlant, policy: AbstractPolicy, z0s):
    # Augmented start [z, J = 0, J_c = 0, c0] of one member (n_z,) or members as columns.
    c0 = policy.initial_controller_state()
    if jnp.ndim(z0s) == 1:
        return jnp.concatenate([z0s, jnp.zeros(2), c0])
    B = z0s.shape[1]
    return jnp.concatenate([z0s, jnp.zeros((2, B)), jnp.broadcast_to(c0[:, None], (c0.size, B))])


def _member_params(plant):
    # Per-member parameters of a PlantMembers (vmapped with the members), else None.
    return plant.params if isinstance(plant, PlantMembers) else None


def _one_plant(plant, params):
    # One member's plant inside a vmap over members (``params``: its parameters, or None).
    return plant if params is None else plant.with_params(params)


def _applied_inputs(plant, policy, zs, cs, ds, noise, gain):
    # u = g ∘ κ at saved states: one member's (T, ·) arrays.
    def one(z, c, d):
        y_meas = plant.measurements(z, d) + noise
        return gain * policy.output(y_meas, c)

    return jax.vmap(one)(zs, cs, ds)


def _simulate_one(plant, policy, z0, noise, gain, dist, ts, t0, cost_start, opts, max_steps):
    cs_value = _checks.cost_start_value(cost_start)
    sol = solve(
        policy_term(plant),
        _start(plant, policy, z0),
        (policy, noise, dist, gain, cs_value),
        t0,
        ts[-1],
        diffrax.SaveAt(ts=ts),
        step_controller(dist.jump_times, cost_start, opts),
        opts,
        max_steps,
    )
    n, ys = plant.n_states, sol.ys
    zs, cs = ys[:, :n], ys[:, n + 2 :]
    ds = jax.vmap(dist)(ts)
    return ClosedLoopSolution(
        ts=ts,
        zs=zs,
        us=_applied_inputs(plant, policy, zs, cs, ds, noise, gain),
        ds=ds,
        cs=cs,
        objective=ys[:, n],
        cumulative=ys[:, n + 1],
        result=sol.result,
        ok=(sol.result == diffrax.RESULTS.successful) & jnp.all(jnp.isfinite(ys)),
        num_steps=sol.stats["num_steps"],
    )


def _simulate_joint(
    plant, policy, z0s, noises, gains, dist, d_batched, ts, t0, cost_start, opts, max_steps
):
    """All members in one ODE (``batching="joint"``); returns the batched ClosedLoopSolution."""
    B, n, T = z0s.shape[0], plant.n_states, ts.shape[0]
    jumps = dist.jump_times if not d_batched else jnp.zeros((0,))
    sol = solve(
        joint_policy_term(plant, d_shared=not d_batched),
        _start(plant, policy, z0s.T),
        (
            policy,
            noises.T,
            dist.T if d_batched else dist,
            gains.T,
            _checks.cost_start_value(cost_start),
        ),
        t0,
        ts[-1],
        diffrax.SaveAt(ts=ts),
        step_controller(jumps, cost_start, opts, joint=True),
        opts,
        max_steps,
    )
    ys = jnp.transpose(sol.ys, (2, 0, 1))  # (T, k, B) -> (B, T, k)
    zs, cs = ys[..., :n], ys[..., n + 2 :]
    if d_batched:
        ds = jnp.broadcast_to(dist[:, None, :], (B, T, plant.n_disturbances))
    else:
        ds = jnp.broadcast_to(jax.vmap(dist)(ts), (B, T, plant.n_disturbances))
    inputs = lambda z, c, d, eta, g, p: _applied_inputs(
        _one_plant(plant, p), policy, z, c, d, eta, g
    )
    ok = (sol.result == diffrax.RESULTS.successful) & jnp.all(jnp.isfinite(ys), axis=(1, 2))
    return ClosedLoopSolution(
        ts=jnp.broadcast_to(ts, (B, T)),
        zs=zs,
        us=jax.vmap(inputs)(zs, cs, ds, noises, gains, _member_params(plant)),
        ds=ds,
        cs=cs,
        objective=ys[..., n],
        cumulative=ys[..., n + 1],
        result=jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (B,)), sol.result),
        ok=ok,
        num_steps=jnp.broadcast_to(sol.stats["num_steps"], (B,)),
    )


@eqx.filter_jit
def _simulate_batch_jit(
    plant, policy, z0s, noises, gains, dist, d_batched, ts, t0, cost_start, opts, max_steps
):
    def one(z0, noise, gain, d, params):
        dseq = _checks.as_sequence(plant, d) if d_batched else dist
        return _simulate_one(
            _one_plant(plant, params),
            policy,
            z0,
            noise,
            gain,
            dseq,
            ts,
            t0,
            cost_start,
            opts,
            max_steps,
        )

    params = _member_params(plant)
    if z0s.shape[0] == 1:  # one solve, no batching machinery (either mode)
        d1 = dist[0] if d_batched else None
        p1 = None if params is None else jax.tree_util.tree_map(lambda a: a[0], params)
        sol = one(z0s[0], noises[0], gains[0], d1, p1)
        return jax.tree_util.tree_map(lambda a: a[None], sol)
    if opts.batching == "joint":
        return _simulate_joint(
            plant, policy, z0s, noises, gains, dist, d_batched, ts, t0, cost_start, opts, max_steps
        )
    d_in = dist if d_batched else jnp.zeros((z0s.shape[0],))
    return jax.vmap(one)(z0s, noises, gains, d_in, params)


def simulate(
    plant: AbstractPlant,
    policy: AbstractPolicy,
    z0: Float[Array, " nz"],
    disturbances: DisturbanceSequence | Float[Array, " nd"],
    ts: Float[Array, " T"],
    *,
    noise: Float[Array, " m"] | None = None,
    gain_error: Float[Array, " nu"] | None = None,
    mismatch: Mismatch | None = None,
    t0: float = 0.0,
    cost_start: float | None = COST_START,
    options: SolverOptions | None = None,
    throw: bool = True,
) -> ClosedLoopSolution:
    """One continuous closed-loop trajectory from ``z0`` at ``t0``, saved at ``ts`` (minutes).

    **Arguments:** ``disturbances``: a :class:`DisturbanceSequence` or a constant d (n_d,);
    ``noise``: η (m,) held along the trajectory (zeros if None); ``gain_error``: g (n_u,), the
    plant receives g ∘ κ; ``mismatch``: a :class:`~distil_jax.Mismatch`, the plant simulated
    is ``mismatch.apply(plant)`` (and its gain error, if any, replaces ``gain_error``) while
    the policy is unchanged; ``cost_start``: where the cumulative objective starts (None =
    t0); ``options``: :class:`SolverOptions`. The run ends at ``ts[-1]``.

    **Returns** a :class:`ClosedLoopSolution`.

    **Raises** ValueError for bad inputs (a mismatch that does not fit the plant, a gain error
    given twice); SolverFailure if the solve fails and ``throw``.
    """
    plant, gain_error = with_mismatch(plant, mismatch, gain_error)
    sol = simulate_batch(
        plant,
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


def _batch_disturbances(plant, disturbances, B: int):
    # (sequence or constants (n_d, B) layout handled by the caller, per-member flag)
    if isinstance(disturbances, DisturbanceSequence):
        return _checks.as_sequence(plant, disturbances), False
    d = jnp.asarray(disturbances, jnp.float64)
    nd = plant.n_disturbances
    if d.shape == (nd,):
        return _checks.as_sequence(plant, d), False
    if d.shape == (B, nd):
        plant.check_disturbance_values(d, "disturbances")
        return d, True
    raise ValueError(
        f"disturbances must be a DisturbanceSequence, ({nd},) or ({B}, {nd}); got {d.shape}."
    )


def _batch_inputs(plant, z0s, noise, gain_error):
    n, m, nu = plant.n_states, plant.n_measurements, plant.n_inputs
    if z0s.ndim != 2 or z0s.shape[1] != n or z0s.shape[0] < 1:
        raise ValueError(f"z0s must have shape (B, {n}) with B >= 1; got shape {z0s.shape}.")
    B = z0s.shape[0]
    noises = jnp.zeros((B, m)) if noise is None else jnp.asarray(noise, jnp.float64)
    if noises.shape != (B, m):
        raise ValueError(f"noise must have shape ({B}, {m}); got shape {noises.shape}.")
    gains = jnp.ones((nu,)) if gain_error is None else jnp.asarray(gain_error, jnp.float64)
    if gains.shape == (nu,):
        gains = jnp.broadcast_to(gains, (B, nu))
    if gains.shape != (B, nu):
        raise ValueError(f"gain_error must have shape ({nu},) or ({B}, {nu}); got {gains.shape}.")
    return noises, gains


def simulate_batch(
    plant: AbstractPlant,
    policy: AbstractPolicy,
    z0s: Float[Array, "B nz"],
    disturbances: DisturbanceSequence | Float[Array, " nd"] | Float[Array, "B nd"],
    ts: Float[Array, " T"],
    *,
    noise: Float[Array, "B m"] | None = None,
    gain_error: Float[Array, " nu"] | Float[Array, "B nu"] | None = None,
    mismatch: Mismatch | None = None,
    t0: float = 0.0,
    cost_start: float | None = COST_START,
    options: SolverOptions | None = None,
    throw: bool = True,
    _single: bool = False,
) -> ClosedLoopSolution:
    """B closed-loop trajectories in ONE solve (``options.batching``): member b starts at
    ``z0s[b]`` with noise ``noise[b]`` and constant disturbances ``disturbances[b]`` if (B, n_d)
    (a (n_d,) or a :class:`DisturbanceSequence` is shared); ``gain_error`` (n_u,) or (B, n_u);
    ``mismatch``: one :class:`~distil_jax.Mismatch` for every member or one per member
    (``members=B``), as in :func:`simulate`.

    **Returns** a :class:`ClosedLoopSolution` with a leading batch axis and per-member ``ok``.

    **Raises** ValueError for bad inputs; SolverFailure naming the failed members if ``throw``.
    """
    opts = SolverOptions() if options is None else options
    z0s = jnp.asarray(z0s, dtype=jnp.float64)
    B = z0s.shape[0] if z0s.ndim == 2 else None
    plant, gain_error = with_mismatch(plant, mismatch, gain_error, B)
    noises, gains = _batch_inputs(plant, z0s, noise, gain_error)
    _checks.check_policy(policy)
    _checks.check_values(plant, z0s, noises, gains)
    t0 = _checks.check_time(t0, "t0")
    cost_start = _checks.check_cost_start(cost_start)
    ts = _checks.check_ts(ts, t0)
    dist, d_batched = _batch_disturbances(plant, disturbances, z0s.shape[0])
    max_steps = opts.max_steps
    if max_steps is None:
        if not is_concrete(ts):
            raise ValueError("under a trace give options.max_steps explicitly.")
        max_steps = default_max_steps(float(ts[-1]) - t0)
    sol = _simulate_batch_jit(
        plant, policy, z0s, noises, gains, dist, d_batched, ts, t0, cost_start, opts, max_steps
    )
    if throw and is_concrete(sol.ok):
        what = "simulate" if _single else "simulate_batch"
        _checks.raise_failures(sol.ok, sol.result, what, joint=opts.batching == "joint")
    return sol


def _objective_at_t1(sol, n: int):
    # (J, ok) at the end of a SaveAt(t1=True) solve, one member (k,) or members as columns.
    y1 = sol.ys[-1]
    ok = (sol.result == diffrax.RESULTS.successful) & jnp.all(jnp.isfinite(y1), axis=0)
    return y1[n], ok


def _check_horizon(horizon) -> float:
    if not horizon > 0:
        raise ValueError(f"the horizon must be > 0 minutes; got {horizon}.")
    return float(horizon)


def trajectory_objective(
    plant: AbstractPlant,
    policy: AbstractPolicy,
    z0: Float[Array, " nz"],
    noise: Float[Array, " m"],
    d: Float[Array, " nd"] | DisturbanceSequence,
    horizon: float,
    *,
    gain_error: Float[Array, " nu"] | None = None,
    mismatch: Mismatch | None = None,
    options: SolverOptions | None = None,
) -> tuple[Float[Array, ""], Bool[Array, ""]]:
    """J = ∫_0^horizon l dt of one closed-loop trajectory with constant d (or d(t) of a
    :class:`~distil_jax.DisturbanceSequence`); returns ``(J, ok)``.

    The training loss of one sample (paper eq. (nn-policy-sampled)); ``mismatch`` as in
    :func:`simulate`. Pure and jittable: nothing is raised for a failed solve, which gives
    ``ok = False`` (the caller must not use J).
    """
    opts = SolverOptions() if options is None else options
    horizon = _check_horizon(horizon)
    plant, gain_error = with_mismatch(plant, mismatch, gain_error)
    _checks.check_common(plant, z0, noise, gain_error)
    _checks.check_values(plant, z0, noise, gain_error)
    noise, gain = _checks.defaults(plant, noise, gain_error)
    dist = _checks.as_sequence(plant, d)
    sol = solve(
        policy_term(plant),
        _start(plant, policy, jnp.asarray(z0, jnp.float64)),
        (policy, noise, dist, gain, -jnp.inf),
        0.0,
        horizon,
        diffrax.SaveAt(t1=True),
        step_controller(dist.jump_times, None, opts),
        opts,
        opts.max_steps or default_max_steps(horizon),
    )
    return _objective_at_t1(sol, plant.n_states)


def batch_objective(
    plant: AbstractPlant,
    policy: AbstractPolicy,
    z0s: Float[Array, "B nz"],
    noises: Float[Array, "B m"],
    ds: Float[Array, "B nd"] | DisturbanceSequence,
    horizon: float,
    *,
    gain_error: Float[Array, " nu"] | Float[Array, "B nu"] | None = None,
    mismatch: Mismatch | None = None,
    options: SolverOptions | None = None,
) -> tuple[Float[Array, " B"], Bool[Array, " B"]]:
    """J of B closed-loop trajectories (member b: ``z0s[b]``, ``noises[b]``, constant ``ds[b]``)
    over ``horizon`` minutes in one solve; returns ``(J, ok)``, each (B,).

    ``ds`` may instead be one :class:`~distil_jax.DisturbanceSequence` per member, stacked
    (``times`` (B, K), ``values`` (B, K, n_d); e.g. ``jax.vmap(DisturbanceSequence)(times,
    values)``): member b then sees its own piecewise-constant d(t). The solve steps to every
    member's jumps (``jump_ts``; fixed steps, which would not stop there, raise ValueError).

    The training loss's minibatch. ``gain_error``: (n_u,) or (B, n_u); ``mismatch``: one
    :class:`~distil_jax.Mismatch` for all members or one per member (``members=B``; the joint
    ODE then evaluates each member's plant with its own parameters). ``options.batching``
    chooses one joint ODE (default) or a ``jax.vmap`` of :func:`trajectory_objective`; a batch
    of one is a plain single solve. Pure and jittable.
    """
    opts = SolverOptions() if options is None else options
    horizon = _check_horizon(horizon)
    n, m, nd = plant.n_states, plant.n_measurements, plant.n_disturbances
    B = jnp.shape(z0s)[0] if jnp.ndim(z0s) == 2 else -1
    if jnp.shape(z0s) != (B, n) or B < 1:
        raise ValueError(f"z0s must have shape (B, {n}) with B >= 1; got {jnp.shape(z0s)}.")
    sequences = isinstance(ds, DisturbanceSequence)
    d_shape = jnp.shape(ds.values) if sequences else jnp.shape(ds)
    d_ok = (
        len(d_shape) == 3 and d_shape[0] == B and d_shape[2] == nd
        if sequences
        else d_shape == (B, nd)
    )
    if jnp.shape(noises) != (B, m) or not d_ok:
        want = f"({B}, K, {nd}) (stacked sequences)" if sequences else f"({B}, {nd})"
        raise ValueError(
            f"noises and ds must have shapes ({B}, {m}) and {want}; got "
            f"{jnp.shape(noises)} and {d_shape}."
        )
    plant, gain_error = with_mismatch(plant, mismatch, gain_error, B)
    _, gains = _batch_inputs(plant, jnp.asarray(z0s), noises, gain_error)
    _checks.check_common(plant, z0s[0], noises[0], None)
    _checks.check_values(plant, z0s, noises, gain_error)
    plant.check_disturbance_values(ds.values if sequences else ds, "ds")
    params = _member_params(plant)

    def one(z0, eta, d, gain, p):
        return trajectory_objective(
            _one_plant(plant, p), policy, z0, eta, d, horizon, gain_error=gain, options=opts
        )

    if B == 1:
        p1 = None if params is None else jax.tree_util.tree_map(lambda a: a[0], params)
        d1 = jax.tree_util.tree_map(lambda a: a[0], ds)
        J, ok = one(z0s[0], noises[0], d1, gains[0], p1)
        return J[None], ok[None]
    if opts.batching == "vmap":
        return jax.vmap(one)(z0s, noises, ds, gains, params)
    sol = solve(
        joint_policy_term(plant, d_shared=False),
        _start(plant, policy, jnp.asarray(z0s, jnp.float64).T),
        (
            policy,
            jnp.asarray(noises, jnp.float64).T,
            ds if sequences else jnp.asarray(ds, jnp.float64).T,
            gains.T,
            -jnp.inf,
        ),
        0.0,
        horizon,
        diffrax.SaveAt(t1=True),
        step_controller(ds.times[:, 1:-1].reshape(-1), None, opts, joint=True)
        if sequences
        else pid_controller(opts, joint=True),
        opts,
        opts.max_steps or default_max_steps(horizon),
    )
    return _objective_at_t1(sol, n)
