"""Input checks shared by the closed-loop entry points, and the report of failed solves.

Everything a user passes is checked here before a solve: shapes at trace time (ValueError),
concrete values (physical states, finite noise, positive gains, disturbances in their physical
range); traced values pass. A failed solve is reported with diffrax's own messages.
"""

from __future__ import annotations

import math

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

from .._numerics import is_concrete
from ..disturbances import DisturbanceSequence
from ..errors import SolverFailure
from ..plant import AbstractPlant
from ..policy import AbstractPolicy


def as_sequence(plant: AbstractPlant, disturbances) -> DisturbanceSequence:
    """A :class:`DisturbanceSequence`, or a constant d (n_d,) as one (checked either way)."""
    if isinstance(disturbances, DisturbanceSequence):
        if disturbances.n_disturbances != plant.n_disturbances:
            raise ValueError(
                f"the disturbance sequence has {disturbances.n_disturbances} disturbances; the "
                f"plant has {plant.n_disturbances} ({', '.join(plant.disturbance_names)})."
            )
        plant.check_disturbance_values(disturbances.values, "disturbances")
        return disturbances
    d = jnp.asarray(disturbances, dtype=jnp.float64)
    if d.shape != (plant.n_disturbances,):
        raise ValueError(
            "disturbances must be a DisturbanceSequence or d = "
            f"[{', '.join(plant.disturbance_names)}] of shape ({plant.n_disturbances},); got shape "
            f"{d.shape}."
        )
    plant.check_disturbance_values(d, "disturbances")
    # A constant sequence; its times only need to bracket the run (no interior jumps).
    return DisturbanceSequence(jnp.array([0.0, 1.0]), jnp.stack([d, d]))


def check_common(plant: AbstractPlant, z0, noise, gain) -> None:
    """Shapes of one member's start state, noise and gain error."""
    n, m, nu = plant.n_states, plant.n_measurements, plant.n_inputs
    if np.shape(z0) != (n,):
        raise ValueError(
            f"z0 must have shape ({n},) = [{', '.join(plant.state_names[:3])}, ...]; got "
            f"{np.shape(z0)}."
        )
    if noise is not None and np.shape(noise) != (m,):
        raise ValueError(
            f"noise must have shape ({m},) (one entry per candidate measurement); got "
            f"{np.shape(noise)}."
        )
    if gain is not None and np.shape(gain) != (nu,):
        raise ValueError(
            f"gain_error must have shape ({nu},), one factor per input "
            f"[{', '.join(plant.input_names)}]; got {np.shape(gain)}."
        )


def check_values(plant: AbstractPlant, z0s, noises, gains) -> None:
    """Concrete inputs must be physical before a solve: states, finite noise, finite positive
    gains. Traced ones pass."""
    plant.check_state_values(z0s, "z0")
    if noises is not None and is_concrete(noises) and not np.all(np.isfinite(np.asarray(noises))):
        raise ValueError("noise must be finite.")
    if gains is not None and is_concrete(gains):
        g = np.asarray(gains, dtype=float)
        if not np.all(np.isfinite(g) & (g > 0)):
            raise ValueError(f"gain_error must be finite and > 0 (g ∘ u); got {g.tolist()}.")


def defaults(plant: AbstractPlant, noise, gain):
    """Zero noise and unit gains where None."""
    noise = jnp.zeros((plant.n_measurements,)) if noise is None else jnp.asarray(noise, float)
    gain = jnp.ones((plant.n_inputs,)) if gain is None else jnp.asarray(gain, float)
    return noise, gain


def check_policy(policy) -> None:
    """TypeError unless ``policy`` is an :class:`~distil_jax.AbstractPolicy`."""
    if not isinstance(policy, AbstractPolicy):
        raise TypeError(f"policy must be an AbstractPolicy; got {type(policy).__name__}.")


def check_time(value, name: str, *, infinite_ok: bool = False) -> float:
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


def check_cost_start(cost_start):
    """None (count from t0) or a time, ±inf allowed (never / always counted)."""
    return None if cost_start is None else check_time(cost_start, "cost_start", infinite_ok=True)


def cost_start_value(cost_start) -> float:
    """The indicator's threshold: None = count from the start (1(t ≥ −inf) is always 1)."""
    return -math.inf if cost_start is None else float(cost_start)


def check_ts(ts, t0):
    """Save times: a non-empty, finite, non-decreasing 1-D array within [t0, t_end]."""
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


def result_messages(result, members) -> list[str]:
    """diffrax's message for each listed member of a (batched) result."""
    msgs = []
    for b in members:
        item = result if b is None else jax.tree_util.tree_map(lambda a, b=b: a[b], result)
        if bool(item == diffrax.RESULTS.successful):
            msgs.append("non-finite values in the solution (successful solver exit)")
        else:
            msgs.append(str(diffrax.RESULTS[item]))
    return msgs


def raise_failures(ok, result, what: str, joint: bool = False) -> None:
    """Raise :class:`SolverFailure` naming the failed members (none failed: return)."""
    ok_np = np.atleast_1d(np.asarray(ok))
    if ok_np.all():
        return
    bad = np.flatnonzero(~ok_np)
    if jnp.ndim(jax.tree_util.tree_leaves(result)[0]) == 0:
        msgs = sorted(set(result_messages(result, [None])))
    else:
        msgs = sorted(set(result_messages(result, bad.tolist())))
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
