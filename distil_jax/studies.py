"""The paper's studies (§6; docs/studies.md): every controller on the test sequence.

For each NN policy (continuous closed loop, the policy inside the vector field as in training):

* ``no_noise`` — cumulative objective (from t = 15 min; docs/model.md, Objective) without
  measurement noise;
* ``one_noise`` — with one constant noise realisation (the same one for every policy);
* ``mean_noise`` — mean over ``n_noise`` (≥ 100) constant realisations, one batched solve;
* ``extreme_mean`` / ``extreme_worst`` — every noise entry at ± its bound, signs drawn per
  realisation, mean and worst of ``n_extreme`` (≥ 20) realisations;
* ``gain_error`` — no noise, the plant receives [1.1 L_T, 0.9 V_B].

κ_mpc (sampled-data, 30 s, exact state) gets ``no_noise`` and ``gain_error``. Every value is also
reported as a ratio to κ_mpc without noise. The noise realisations are drawn from one seed and are
identical for all policies, so differences between policies are not sampling noise.

The *noise-band spread* used to compare κ_all_nonoise with κ_all is the time average of the
range (max − min over realisations) of each input under the ``mean_noise`` realisations,
divided by the input's span ``u_max − u_min``.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .closed_loop import simulate_batch, simulate_sampled
from .disturbances import DisturbanceSequence
from .measurements import NoiseModel
from .plant import AbstractPlant
from .policy import AbstractPolicy

__all__ = [
    "PAPER_TABLE5",
    "PAPER_SELECTION",
    "PolicyEvaluation",
    "evaluate_policy",
    "evaluate_mpc",
    "ratios_to_mpc",
]

#: Paper Table 5 (cumulative objective on the paper's test sequence): no noise / one noise
#: realisation / averaged over noise realisations.
PAPER_TABLE5: dict[str, dict[str, float]] = {
    "mpc": {"no_noise": 0.0076},
    "all": {"no_noise": 0.0092, "one_noise": 0.0079, "mean_noise": 0.0096},
    "sel": {"no_noise": 0.0087, "one_noise": 0.0103, "mean_noise": 0.0094},
    "reg": {"no_noise": 0.0142, "one_noise": 0.0175, "mean_noise": 0.0157},
}
#: κ_reg's selection in the paper (§6.1.2).
PAPER_SELECTION = ("T1", "T3", "T5", "T6", "T7", "T10", "T13", "F", "qF")

GAIN_ERROR = (1.1, 0.9)


@dataclasses.dataclass
class PolicyEvaluation:
    """Metrics (floats) and traces (NumPy arrays for the figures) of one controller."""

    metrics: dict[str, Any]
    traces: dict[str, np.ndarray]


def _save_times(sequence: DisturbanceSequence, dt: float) -> np.ndarray:
    t_end = float(sequence.t_end)
    n = int(np.ceil(t_end / dt - 1e-9))
    ts = dt * np.arange(n + 1, dtype=float)
    ts[-1] = t_end
    return ts


def evaluate_policy(
    plant: AbstractPlant,
    policy: AbstractPolicy,
    sequence: DisturbanceSequence,
    *,
    seed: int = 0,
    n_noise: int = 100,
    n_extreme: int = 20,
    gain_error=GAIN_ERROR,
    dt: float = 0.5,
    noise_model: NoiseModel | None = None,
) -> PolicyEvaluation:
    """All studies of one NN policy on ``sequence`` from the equimolar start (see module doc)."""
    if n_noise < 2 or n_extreme < 1:
        raise ValueError(f"need n_noise >= 2 and n_extreme >= 1; got {n_noise}, {n_extreme}.")
    noise_model = NoiseModel(plant) if noise_model is None else noise_model
    ts = jnp.asarray(_save_times(sequence, dt))
    z0 = plant.initial_state()
    k_noise, k_extreme = jax.random.split(jax.random.PRNGKey(seed))
    etas = noise_model.sample(k_noise, (n_noise,))
    extremes = noise_model.extreme(k_extreme, (n_extreme,))
    zero = noise_model.zeros((1,))
    wall = time.perf_counter()

    def run(noise, gain=None):
        sol = simulate_batch(
            plant,
            policy,
            jnp.broadcast_to(z0, (noise.shape[0], z0.shape[0])),
            sequence,
            ts,
            noise=noise,
            gain_error=gain,
        )
        return sol

    # One batched solve for the nominal run, the noise realisations and the extreme ones.
    allnoise = jnp.concatenate([zero, etas, extremes])
    sol = run(allnoise)
    J = np.asarray(sol.cumulative_objective)
    J_nom, J_noise, J_ext = J[0], J[1 : 1 + n_noise], J[1 + n_noise :]
    us = np.asarray(sol.us)
    u_noise, u_ext = us[1 : 1 + n_noise], us[1 + n_noise :]
    span = np.asarray(plant.u_max - plant.u_min)
    spread = (u_noise.max(axis=0) - u_noise.min(axis=0)).mean(axis=0) / span
    spread_ext = (u_ext.max(axis=0) - u_ext.min(axis=0)).mean(axis=0) / span
    sol_gain = run(zero, jnp.asarray(gain_error, jnp.float64))
    metrics = {
        "no_noise": float(J_nom),
        "one_noise": float(J_noise[0]),
        "mean_noise": float(J_noise.mean()),
        "std_noise": float(J_noise.std(ddof=1)),
        "n_noise": int(n_noise),
        "extreme_mean": float(J_ext.mean()),
        "extreme_worst": float(J_ext.max()),
        "n_extreme": int(n_extreme),
        "gain_error": float(np.asarray(sol_gain.cumulative_objective)[0]),
        "noise_band_spread": dict(zip(plant.input_names, map(float, spread), strict=True)),
        "extreme_band_spread": dict(zip(plant.input_names, map(float, spread_ext), strict=True)),
        "total_objective_no_noise": float(np.asarray(sol.total_objective)[0]),
        "measurements": list(policy.measurement_names),
        "wall_seconds": time.perf_counter() - wall,
    }
    zs = np.asarray(sol.zs)
    worst = int(np.argmax(J_ext))
    traces = {
        "t": np.asarray(ts),
        "z_nominal": zs[0],
        "u_nominal": us[0],
        "z_one_noise": zs[1],
        "u_noise_lo": u_noise.min(axis=0),
        "u_noise_hi": u_noise.max(axis=0),
        "z_extreme_worst": zs[1 + n_noise + worst],
        "u_extreme_lo": u_ext.min(axis=0),
        "u_extreme_hi": u_ext.max(axis=0),
        "z_gain_error": np.asarray(sol_gain.zs)[0],
        "u_gain_error": np.asarray(sol_gain.us)[0],
    }
    return PolicyEvaluation(metrics, traces)


def evaluate_mpc(
    plant: AbstractPlant,
    sequence: DisturbanceSequence,
    *,
    gain_error=GAIN_ERROR,
    dt: float = 0.5,
    progress: bool = False,
    **nmpc_options,
) -> PolicyEvaluation:
    """κ_mpc on ``sequence`` (sampled-data, exact state): no noise and with the gain error."""
    from .nmpc import NMPC

    out: dict[str, Any] = {}
    traces: dict[str, np.ndarray] = {}
    wall = time.perf_counter()
    for label, gain in (("no_noise", None), ("gain_error", gain_error)):
        ctrl = NMPC(plant, sample_time=dt, **nmpc_options)
        res = simulate_sampled(
            plant,
            ctrl,
            sequence,
            plant.initial_state(),
            dt=dt,
            gain_error=None if gain is None else jnp.asarray(gain, jnp.float64),
            progress=progress,
        )
        out[label] = res.cumulative_objective
        if label == "no_noise":
            out["total_objective_no_noise"] = res.total_objective
            out["solver"] = ctrl.summary() if hasattr(ctrl, "summary") else {}
            traces.update(t=res.t, z_nominal=res.z, u_nominal=res.u)
        else:
            out["solver_gain_error"] = ctrl.summary() if hasattr(ctrl, "summary") else {}
            traces.update(z_gain_error=res.z, u_gain_error=res.u)
    out["wall_seconds"] = time.perf_counter() - wall
    return PolicyEvaluation(out, traces)


def ratios_to_mpc(metrics: dict[str, Any], mpc_no_noise: float) -> dict[str, float]:
    """Every scalar objective of ``metrics`` divided by κ_mpc's no-noise objective."""
    keys = ("no_noise", "one_noise", "mean_noise", "extreme_mean", "extreme_worst", "gain_error")
    return {k: float(metrics[k]) / mpc_no_noise for k in keys if k in metrics}
