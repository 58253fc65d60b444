"""The sampled-data closed loop: the controller evaluated every ``dt`` and its output held.

A JAX policy runs in one jitted ``lax.scan`` over samples; any Python
:class:`~distil_jax.controllers.SampledController` (the NMPC) runs in a Python loop over samples
calling one jitted single-interval plant solve. A policy with internal states reads the
measurement at each sample; over the interval its states integrate with the plant, driven by that
held measurement, while its output is held (a zero-order hold on both sides).
"""

from __future__ import annotations

import dataclasses
import math
import time

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..disturbances import DisturbanceSequence
from ..errors import SolverFailure
from ..mismatch import Mismatch, with_mismatch
from ..plant import AbstractPlant
from ..policy import AbstractPolicy
from ..progress import as_progress_meter
from . import _checks
from .options import COST_START, SolverOptions, default_max_steps, solve, step_controller
from .vector_field import plant_vector_field

__all__ = ["SampledResult", "sample_times", "simulate_sampled"]


@dataclasses.dataclass(frozen=True)
class SampledResult:
    """A sampled-data run (NumPy arrays). Row k is time ``t[k]`` (every ``dt``, the last row at
    ``t_end``).

    ``z`` (N+1, n_z) states; ``u`` (N+1, n_u) inputs as applied to the plant over
    [t_k, t_{k+1}) (after the gain error; the last row is the controller's output at the final
    state); ``u_controller`` the same before the gain error; ``d`` (N+1, n_d) disturbances;
    ``c`` (N+1, n_c) a policy's own states (n_c = 0 otherwise); ``objective`` (N+1,)
    ∫_{t0}^{t_k} l dt; ``cumulative`` (N+1,) ∫ l dt from ``cost_start``;
    ``cumulative_objective`` and ``total_objective`` their final values; ``stats``: per-interval
    ``num_steps``/``num_rejected`` (N,), per-call ``controller_seconds`` (N+1,) for Python
    controllers, and ``solve_seconds`` (total wall time).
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
    c: np.ndarray | None = None


def _interval_solve(
    plant, y, u, dist, ta, tb, cost_start, opts, max_steps, policy=None, y_meas=None
):
    """The plant over [ta, tb] with the input u held (and a policy's states driven by the held
    measurement ``y_meas``); returns (y(tb), ok, steps, rejected)."""

    # Stages evaluated at exactly t = tb belong to [ta, tb): clamp t so that a disturbance
    # change or the cost start at tb takes effect in the next interval, not this one.
    t_last = jnp.nextafter(jnp.asarray(tb, jnp.float64), -jnp.inf)
    n = plant.n_states

    def vf(t, y, args):
        u, dist, cost_start = args
        tc = jnp.clip(t, ta, t_last)
        dy = plant_vector_field(plant, y, u, dist(tc), tc, cost_start)
        if policy is None or policy.n_controller_states == 0:
            return dy
        return jnp.concatenate([dy, policy.state_rhs(y_meas, y[n + 2 :])])

    sol = solve(
        diffrax.ODETerm(vf),
        y,
        (u, dist, cost_start),
        ta,
        tb,
        diffrax.SaveAt(t1=True),
        step_controller(dist.jump_times, cost_start, opts),
        opts,
        max_steps,
    )
    y1 = sol.ys[-1]
    ok = (sol.result == diffrax.RESULTS.successful) & jnp.all(jnp.isfinite(y1))
    return y1, ok, sol.stats["num_steps"], sol.stats["num_rejected_steps"]


_interval_solve_jit = eqx.filter_jit(_interval_solve)


@eqx.filter_jit
def _disturbances_at(dist, t):
    return jax.vmap(dist)(t)


@eqx.filter_jit
def _sampled_policy_scan(plant, policy, y0, noise, gain, dist, tgrid, cost_start, opts, max_steps):
    n = plant.n_states

    def control(y, t):
        d = dist(t)
        y_meas = plant.measurements(y[:n], d) + noise
        u_c = policy.output(y_meas, y[n + 2 :])
        return u_c, gain * u_c, d, y_meas

    def body(y, interval):
        ta, tb = interval
        u_c, u, d, y_meas = control(y, ta)
        y1, ok, steps, rej = _interval_solve(
            plant, y, u, dist, ta, tb, cost_start, opts, max_steps, policy, y_meas
        )
        return y1, (y, u_c, u, d, ok, steps, rej)

    y_end, (ys, u_cs, us, ds, oks, steps, rej) = jax.lax.scan(body, y0, (tgrid[:-1], tgrid[1:]))
    u_c_end, u_end, d_end, _ = control(y_end, tgrid[-1])
    cat = lambda a, b: jnp.concatenate([a, b[None]])
    return (cat(ys, y_end), cat(u_cs, u_c_end), cat(us, u_end), cat(ds, d_end), oks, steps, rej)


#: Most samples one sampled-data run may have (the arrays it returns hold a row per sample).
MAX_SAMPLES = 10_000_000


def sample_times(t0: float, t_end: float, dt: float) -> np.ndarray:
    """Sample instants t0, t0 + dt, ... and finally t_end (the last interval may be shorter).

    **Raises** ValueError if that is more than :data:`MAX_SAMPLES` samples.
    """
    count = (t_end - t0) / dt
    if not count <= MAX_SAMPLES:
        raise ValueError(
            f"a run from t = {t0:g} to {t_end:g} min sampled every {dt:g} min has {count:.3g} "
            f"samples, more than the {MAX_SAMPLES:,} a run may have; shorten it or sample less "
            "often."
        )
    n = int(math.ceil(count - 1e-9))
    grid = t0 + dt * np.arange(n + 1, dtype=float)
    grid[-1] = t_end
    return grid


def _check_run(plant, disturbances, t_end, t0, dt, cost_start):
    if t_end is None:
        if not isinstance(disturbances, DisturbanceSequence):
            raise ValueError("t_end is required when the disturbances are a constant d.")
        t_end = float(disturbances.t_end)
    t0, t_end, dt = _checks.check_time(t0, "t0"), float(t_end), float(dt)
    cost_start = _checks.check_cost_start(cost_start)
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"the sample time dt must be > 0; got {dt}.")
    if not (math.isfinite(t_end) and t_end > t0):
        raise ValueError(f"t_end must be finite and > t0 = {t0}; got {t_end}.")
    return t_end, t0, dt, cost_start


def simulate_sampled(
    plant: AbstractPlant,
    controller,
    disturbances,
    z0,
    t_end: float | None = None,
    *,
    dt: float = 0.5,
    noise=None,
    gain_error=None,
    mismatch: Mismatch | None = None,
    t0: float = 0.0,
    cost_start: float | None = COST_START,
    options: SolverOptions | None = None,
    clip_tolerance: float = 1e-6,
    progress=False,
) -> SampledResult:
    """Sampled-data closed loop: the controller's output is held over each ``dt`` (minutes).

    **Arguments:** ``controller``: an :class:`~distil_jax.AbstractPolicy` (static or with
    states) or a :class:`~distil_jax.controllers.SampledController` (``reset()`` once, then
    ``ctrl(t, z, y, d)`` per sample with the exact state z, the noisy candidate measurements y
    and the current d). ``disturbances``: a sequence or a constant d. ``t_end`` defaults to the
    sequence's end. ``noise`` (m,): a constant bias on y. ``gain_error`` g (n_u,): the plant
    receives g ∘ u. ``mismatch``: a :class:`~distil_jax.Mismatch`; the plant simulated is
    ``mismatch.apply(plant)`` (its gain error, if any, replaces ``gain_error``) while the
    controller is unchanged: an NMPC keeps the model it was built on. ``progress``: bool or an
    :class:`~distil_jax.progress.AbstractProgressMeter` (Python controllers only).

    Python controllers' outputs must be finite with shape (n_u,) and within the input bounds up
    to ``clip_tolerance`` (then clipped to the bounds: solver round-off of an NMPC).

    **Returns** a :class:`SampledResult`.

    **Raises** ValueError for bad inputs or controller outputs (a mismatch that does not fit
    the plant, a gain error given twice); SolverFailure (with the time) if a plant solve fails.
    """
    opts = SolverOptions() if options is None else options
    plant, gain_error = with_mismatch(plant, mismatch, gain_error)
    z0 = jnp.asarray(z0, jnp.float64)
    _checks.check_common(plant, z0, noise, gain_error)
    _checks.check_values(plant, z0, noise, gain_error)
    noise, gain = _checks.defaults(plant, noise, gain_error)
    t_end, t0, dt, cost_start = _check_run(plant, disturbances, t_end, t0, dt, cost_start)
    dist = _checks.as_sequence(plant, disturbances)
    grid = sample_times(t0, t_end, dt)
    max_steps = opts.max_steps or default_max_steps(dt)
    cs = _checks.cost_start_value(cost_start)
    wall = time.perf_counter()
    n = plant.n_states

    if isinstance(controller, AbstractPolicy):
        out = _run_policy(plant, controller, z0, noise, gain, dist, grid, cs, opts, max_steps)
    else:
        if not (callable(controller) and hasattr(controller, "reset")):
            raise TypeError(
                "controller must be an AbstractPolicy or a SampledController (reset() and "
                f"__call__(t, z, y, d)); got {type(controller).__name__}."
            )
        loop = _PythonLoop(plant, controller, noise, gain, dist, grid, cs, opts, max_steps)
        out = loop.run(
            jnp.concatenate([z0, jnp.zeros(2)]), clip_tolerance, as_progress_meter(progress)
        )
    ys, u_cs, us, ds, ctrl_seconds, steps, rej = out

    return SampledResult(
        t=grid,
        z=ys[:, :n],
        u=us,
        u_controller=u_cs,
        d=ds,
        c=ys[:, n + 2 :],
        objective=ys[:, n],
        cumulative=ys[:, n + 1],
        cumulative_objective=float(ys[-1, n + 1]),
        total_objective=float(ys[-1, n]),
        stats={
            "num_steps": steps,
            "num_rejected": rej,
            "controller_seconds": ctrl_seconds,
            "solve_seconds": time.perf_counter() - wall,
        },
    )


def _run_policy(plant, policy, z0, noise, gain, dist, grid, cs, opts, max_steps):
    """A JAX policy in one jitted scan; the outputs as NumPy arrays (as :class:`_PythonLoop`)."""
    y0 = jnp.concatenate([z0, jnp.zeros(2), policy.initial_controller_state()])
    out = _sampled_policy_scan(
        plant, policy, y0, noise, gain, dist, jnp.asarray(grid), cs, opts, max_steps
    )
    ys, u_cs, us, ds, oks, steps, rej = (np.asarray(a) for a in out)
    if not oks.all():
        k = int(np.flatnonzero(~oks)[0])
        raise SolverFailure(
            f"simulate_sampled: plant solve failed on [{grid[k]:g}, {grid[k + 1]:g}] min "
            f"(and {int((~oks).sum()) - 1} later intervals)."
        )
    return ys, u_cs, us, ds, np.zeros(grid.shape[0]), steps, rej


class _PythonLoop:
    """A Python controller sampled every interval, one jitted plant solve per interval."""

    def __init__(self, plant, controller, noise, gain, dist, grid, cs, opts, max_steps):
        self.plant, self.controller, self.dist, self.grid = plant, controller, dist, grid
        self.noise, self.gain = np.asarray(noise), np.asarray(gain)
        self.cs, self.opts, self.max_steps = cs, opts, max_steps
        self.meas = eqx.filter_jit(lambda p, z, d: p.measurements(z, d))
        self.ds = np.array(_disturbances_at(dist, jnp.asarray(grid)))  # d at every sample

    def _control(self, k, z, d, clip_tolerance):
        plant, t = self.plant, float(self.grid[k])
        y_meas = np.asarray(self.meas(plant, z, d)) + self.noise
        tic = time.perf_counter()
        u = np.asarray(self.controller(t, z.copy(), y_meas, d.copy()), dtype=float)
        seconds = time.perf_counter() - tic
        if u.shape != (plant.n_inputs,) or not np.all(np.isfinite(u)):
            raise ValueError(
                f"controller returned {u!r} at t = {t:g} min; expected {plant.n_inputs} finite "
                f"inputs [{', '.join(plant.input_names)}]."
            )
        lo, hi = np.asarray(plant.u_min), np.asarray(plant.u_max)
        if np.any(u < lo - clip_tolerance) or np.any(u > hi + clip_tolerance):
            raise ValueError(
                f"controller returned u = {u.tolist()} at t = {t:g} min, outside the "
                f"input bounds [{lo.tolist()}, {hi.tolist()}]."
            )
        return np.clip(u, lo, hi), seconds

    def run(self, y0, clip_tolerance, meter):
        plant, grid = self.plant, self.grid
        n, N, nu = plant.n_states, grid.shape[0] - 1, plant.n_inputs
        ys = np.empty((N + 1, n + 2))
        u_cs, us = np.empty((N + 1, nu)), np.empty((N + 1, nu))
        ds = self.ds
        steps, rej, ctrl_s = np.zeros(N, dtype=int), np.zeros(N, dtype=int), np.zeros(N + 1)
        self.controller.reset()
        y = y0
        with meter.start(N, "closed loop", "sample") as bar:
            for k in range(N + 1):
                ys[k] = np.asarray(y)
                u, ctrl_s[k] = self._control(k, ys[k, :n].copy(), ds[k].copy(), clip_tolerance)
                u_cs[k], us[k] = u, self.gain * u
                if k == N:
                    break
                y, ok, st, rj = _interval_solve_jit(
                    plant,
                    y,
                    jnp.asarray(us[k]),
                    self.dist,
                    jnp.asarray(grid[k]),
                    jnp.asarray(grid[k + 1]),
                    self.cs,
                    self.opts,
                    self.max_steps,
                )
                steps[k], rej[k] = int(st), int(rj)
                if not bool(ok):
                    raise SolverFailure(
                        f"simulate_sampled: plant solve failed on [{grid[k]:g}, "
                        f"{grid[k + 1]:g}] min with u = {us[k].tolist()}."
                    )
                bar.update(1)
        return ys, u_cs, us, ds, ctrl_s, steps, rej
