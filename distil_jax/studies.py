"""The paper's studies (§6; docs/studies.md): every controller on the test sequence.

For each NN policy (continuous closed loop, the policy inside the vector field as in training):

* ``no_noise`` — cumulative objective (from t = 15 min; docs/model.md, Objective) without
  measurement noise;
* ``one_noise`` — with one constant noise realisation (the same one for every policy);
* ``mean_noise`` — mean over ``n_noise`` (≥ 100) constant realisations, one batched solve;
* ``extreme_mean`` / ``extreme_worst`` — every noise entry at ± its bound, signs drawn per
  realisation, mean and worst of ``n_extreme`` (≥ 20) realisations;
* ``gain_error`` — no noise, the plant receives [1.1 L_T, 0.9 V_B].

κ_mpc (sampled-data, 30 s, exact state) gets ``no_noise`` and ``gain_error``. The output-feedback
NMPC κ_mpc^EKF (and its offset-free form κ_mpc^EKF-OF; docs/estimation.md), which sees only the
noisy measurements, gets ``no_noise``, ``one_noise``, ``mean_noise`` over the first ``n_noise``
of the policies' realisations, and ``gain_error``. Every value is also reported as a ratio to κ_mpc
without noise. The noise realisations are drawn from one seed and are identical for all
controllers, so differences between them are not sampling noise.

The *noise-band spread* used to compare κ_all_nonoise with κ_all is the time average of the
range (max − min over realisations) of each input under the ``mean_noise`` realisations,
divided by the input's span ``u_max − u_min``.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import multiprocessing
import os
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .closed_loop import COST_START, simulate_batch, simulate_sampled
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
    "evaluate_mpc_ekf",
    "mpc_ekf_controller",
    "noise_realisations",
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
#: The column's EKF measurements: four temperatures, with which the offset-free model is detectable
#: (docs/estimation.md, "Detectability").
COLUMN_EKF_MEASUREMENTS = ("T5", "T10", "T16", "T21")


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


def noise_realisations(noise_model: NoiseModel, seed: int, n: int) -> Float[Array, "n m"]:
    """The ``n`` constant noise realisations of the studies drawn from ``seed``: the first ``n``
    of any larger draw (JAX's partitionable Threefry gives row i the same bits for every n), so
    a controller given fewer realisations gets the policies' first ones."""
    k_noise, _ = jax.random.split(jax.random.PRNGKey(seed))
    return noise_model.sample(k_noise, (n,))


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
    _, k_extreme = jax.random.split(jax.random.PRNGKey(seed))
    etas = noise_realisations(noise_model, seed, n_noise)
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


# ----------------------------------------------------------------- output-feedback NMPC
def mpc_ekf_controller(
    plant: AbstractPlant,
    measurements=None,
    *,
    offset_free: bool,
    dt: float = 0.5,
    **nmpc_options,
):
    """κ_mpc^EKF (``offset_free=False``) or κ_mpc^EKF-OF: an
    :class:`~distil_jax.EstimatorController` whose extended Kalman filter reads ``measurements``
    (default: the column's :data:`COLUMN_EKF_MEASUREMENTS`, every candidate for another plant),
    plain or with integrating input disturbances (docs/estimation.md), and whose NMPC samples
    every ``dt`` with ``nmpc_options``.

    **Raises** ValueError for an unknown measurement name.
    """
    from .column import Column
    from .estimation import EstimatorController, ExtendedKalmanFilter

    if measurements is None and isinstance(plant, Column):
        measurements = COLUMN_EKF_MEASUREMENTS
    ekf = ExtendedKalmanFilter(
        plant, measurements, disturbance_model="input" if offset_free else None
    )
    return EstimatorController(ekf, sample_time=dt, **nmpc_options)


def _mpc_ekf_runs(
    plant, sequence, jobs, *, offset_free, measurements, dt, cost_start, nmpc_options, done=None
):
    """Closed-loop runs of κ_mpc^EKF(-OF) from the plant's initial state, one per job
    ``(noise, gain)``, with one controller (``simulate_sampled`` resets it before each run):
    each run's arrays, objectives and the controller's records and summary. ``done()`` is
    called after each run."""
    ctrl = mpc_ekf_controller(plant, measurements, offset_free=offset_free, dt=dt, **nmpc_options)
    out = []
    for noise, gain in jobs:
        res = simulate_sampled(
            plant,
            ctrl,
            sequence,
            plant.initial_state(),
            dt=dt,
            cost_start=cost_start,
            noise=None if noise is None else jnp.asarray(noise, jnp.float64),
            gain_error=None if gain is None else jnp.asarray(gain, jnp.float64),
        )
        rec = ctrl.records
        out.append(
            {
                "J": float(res.cumulative_objective),
                "total": float(res.total_objective),
                "t": res.t,
                "z": res.z,
                "u": res.u,
                "t_estimate": np.asarray(rec["t"]),
                "estimate": np.asarray(rec["z_hat"]),
                "truth": np.asarray(rec["z_true"]),
                "w_hat": np.asarray(rec["w_hat"][-1]) if rec["w_hat"] else np.zeros(0),
                "nmpc_seconds": np.array([r.wall_time for r in ctrl.nmpc.stats], dtype=float),
                "estimator_seconds": np.asarray(rec["estimator_seconds"]),
                "summary": ctrl.summary(),
                "tracked": list(ctrl.tracked),
                "measurements": list(ctrl.estimator.measurement_names),
            }
        )
        if done is not None:
            done()
    return out


def _one_core_worker(core: multiprocessing.Queue) -> None:
    """A spawned worker's initializer: pinned to one core (where the OS lets it) before JAX
    starts, so several workers do not share the cores XLA would otherwise spread over."""
    cpu = core.get()
    if cpu >= 0 and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {cpu})
        except OSError:  # the core is not ours to take: run unpinned
            pass


def _run_all(plant, sequence, jobs, workers: int, progress, **kwargs) -> list[dict]:
    """Every job through :func:`_mpc_ekf_runs`, in order; ``workers`` > 1 splits them
    round-robin over that many spawned processes (results identical to one)."""
    from .progress import as_progress_meter

    with as_progress_meter(progress).start(len(jobs), "κ_mpc^EKF runs", unit="run") as bar:
        if workers == 1:
            return _mpc_ekf_runs(plant, sequence, jobs, done=bar.update, **kwargs)
        ctx = multiprocessing.get_context("spawn")
        cores = ctx.Queue()
        available = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
        for i in range(workers):
            cores.put(available[i % len(available)] if available else -1)
        chunks = [list(range(i, len(jobs), workers)) for i in range(workers)]
        out: list[dict] = [{} for _ in jobs]
        with concurrent.futures.ProcessPoolExecutor(
            workers, mp_context=ctx, initializer=_one_core_worker, initargs=(cores,)
        ) as pool:
            futures = {
                pool.submit(_mpc_ekf_runs, plant, sequence, [jobs[i] for i in c], **kwargs): c
                for c in chunks
            }
            for fut in concurrent.futures.as_completed(futures):
                for i, run in zip(futures[fut], fut.result(), strict=True):
                    out[i] = run
                bar.update(len(futures[fut]))
        return out


def evaluate_mpc_ekf(
    plant: AbstractPlant,
    sequence: DisturbanceSequence,
    *,
    offset_free: bool,
    measurements=None,
    n_noise: int = 10,
    seed: int = 0,
    gain_error=GAIN_ERROR,
    dt: float = 0.5,
    noise_model: NoiseModel | None = None,
    workers: int = 1,
    progress: bool = False,
    cost_start: float | None = COST_START,
    **nmpc_options,
) -> PolicyEvaluation:
    """κ_mpc^EKF (``offset_free=False``) or κ_mpc^EKF-OF on ``sequence`` from the plant's
    initial state (module doc; the controller from :func:`mpc_ekf_controller`).

    **Arguments:** as :func:`evaluate_mpc`, and ``offset_free``; ``measurements`` the filter
    reads; ``n_noise`` (≥ 1) realisations, the first of :func:`evaluate_policy`'s with the same
    ``seed``; ``cost_start``: where the objective starts (docs/model.md, Objective); ``workers``:
    runs in parallel processes (spawned, one core each; the runs are
    independent, so the results equal those with one worker).

    **Returns** a :class:`PolicyEvaluation`: metrics ``no_noise``, ``one_noise``,
    ``mean_noise``, ``std_noise``, ``n_noise``, ``gain_error``, the estimator's RMS error of the
    tracked states (x_1, x_n for the column) per study, the median estimator step and NMPC solve
    (s); traces of the no-noise run (``z_nominal``, ``u_nominal``), the gain-error run, and the
    estimate against the truth of the tracked states without noise and with the first
    realisation (``estimate_*``, ``truth_*`` at ``t_estimate``).

    **Raises** ValueError for ``n_noise`` < 1 or ``workers`` < 1.
    """
    if n_noise < 1 or workers < 1:
        raise ValueError(f"need n_noise >= 1 and workers >= 1; got {n_noise}, {workers}.")
    jobs = mpc_ekf_cases(
        plant, n_noise=n_noise, seed=seed, gain_error=gain_error, noise_model=noise_model
    )
    wall = time.perf_counter()
    runs = _run_all(
        plant,
        sequence,
        jobs,
        min(workers, len(jobs)),
        progress,
        offset_free=offset_free,
        measurements=measurements,
        dt=dt,
        cost_start=cost_start,
        nmpc_options=nmpc_options,
    )
    return mpc_ekf_evaluation(runs, offset_free, workers, time.perf_counter() - wall)


def mpc_ekf_cases(
    plant: AbstractPlant,
    *,
    n_noise: int = 10,
    seed: int = 0,
    gain_error=GAIN_ERROR,
    noise_model: NoiseModel | None = None,
) -> list[tuple]:
    """:func:`evaluate_mpc_ekf`'s closed-loop runs as ``(noise, gain_error)`` pairs, in its
    order: no noise, the ``n_noise`` realisations, the gain error (None: none)."""
    noise_model = NoiseModel(plant) if noise_model is None else noise_model
    etas = np.asarray(noise_realisations(noise_model, seed, n_noise))
    return [(None, None), *((eta, None) for eta in etas), (None, np.asarray(gain_error, float))]


def mpc_ekf_runs(
    plant: AbstractPlant,
    sequence: DisturbanceSequence,
    cases: list[tuple],
    *,
    offset_free: bool,
    measurements=None,
    dt: float = 0.5,
    cost_start: float | None = COST_START,
    **nmpc_options,
) -> list[dict]:
    """Some of :func:`evaluate_mpc_ekf`'s runs (``cases``: some of :func:`mpc_ekf_cases`), here:
    each run's arrays, objectives and the controller's records and summary. A run does not
    depend on the others, so the runs can be split over processes and put together again with
    :func:`mpc_ekf_evaluation`."""
    return _mpc_ekf_runs(
        plant,
        sequence,
        cases,
        offset_free=offset_free,
        measurements=measurements,
        dt=dt,
        cost_start=cost_start,
        nmpc_options=nmpc_options,
    )


def mpc_ekf_evaluation(runs: list[dict], offset_free: bool, workers: int, wall: float):
    """:func:`evaluate_mpc_ekf`'s metrics and traces from its runs (no noise, the noise
    realisations, the gain error: all of :func:`mpc_ekf_cases`, in order); ``workers`` and
    ``wall`` (s) are recorded."""
    nominal, noisy, gain = runs[0], runs[1:-1], runs[-1]
    J_noise = np.array([r["J"] for r in noisy])
    tracked = nominal["tracked"]

    def rms(run) -> dict[str, float]:
        return run["summary"]["estimator_rms_error"]

    metrics = {
        "no_noise": nominal["J"],
        "one_noise": float(J_noise[0]),
        "mean_noise": float(J_noise.mean()),
        "std_noise": float(J_noise.std(ddof=1)) if J_noise.size > 1 else 0.0,
        "n_noise": int(J_noise.size),
        "gain_error": gain["J"],
        "total_objective_no_noise": nominal["total"],
        "offset_free": bool(offset_free),
        "measurements": nominal["measurements"],
        "estimator_rms_error": rms(nominal),
        "estimator_rms_error_one_noise": rms(noisy[0]),
        "estimator_rms_error_mean_noise": {
            s: float(np.mean([rms(r)[s] for r in noisy])) for s in tracked
        },
        "estimator_rms_error_gain_error": rms(gain),
        "estimator_seconds_median": float(
            np.median(np.concatenate([r["estimator_seconds"] for r in runs]))
        ),
        "nmpc_seconds_median": float(np.median(np.concatenate([r["nmpc_seconds"] for r in runs]))),
        "nmpc_failures": int(sum(r["summary"]["nmpc"]["n_failures"] for r in runs)),
        "w_hat_gain_error": gain["w_hat"].tolist(),
        "solver": nominal["summary"]["nmpc"],
        "solver_gain_error": gain["summary"]["nmpc"],
        "tracked": tracked,
        "workers": int(workers),
        "wall_seconds": wall,
    }
    traces = {"t": nominal["t"], "t_estimate": nominal["t_estimate"]}
    for label, run in (("nominal", nominal), ("first_noise", noisy[0]), ("gain_error", gain)):
        for key in ("z", "u", "estimate", "truth"):
            traces[f"{key}_{label}"] = run[key]
    return PolicyEvaluation(metrics, traces)


def ratios_to_mpc(metrics: dict[str, Any], mpc_no_noise: float) -> dict[str, float]:
    """Every scalar objective of ``metrics`` divided by κ_mpc's no-noise objective."""
    keys = ("no_noise", "one_noise", "mean_noise", "extreme_mean", "extreme_worst", "gain_error")
    return {k: float(metrics[k]) / mpc_no_noise for k in keys if k in metrics}
