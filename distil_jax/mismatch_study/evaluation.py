"""The mismatch study's evaluations: every controller on the test sequence in every case, each
run a job that writes its objective into the study's directory
(:mod:`distil_jax.mismatch_study`)."""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np

from .._io import atomic_file
from .._study_jobs import _LOAD_ERRORS, output_ready
from .plan import (
    _TRACED,
    SOURCE_POLICIES,
    TRAINED_POLICIES,
    MismatchRun,
    _nmpc_key,
    _nmpc_runs,
    _sweep_names,
    study_cases,
)
from .training import _source_policy, _sweep_selection


def _sequence(run: MismatchRun):
    from ..disturbances import read_disturbances

    return read_disturbances(run.path("sequences", "test.csv"))


def _noise(run: MismatchRun, n: int):
    from ..measurements import NoiseModel
    from ..studies import noise_realisations

    return np.asarray(noise_realisations(NoiseModel(run.column), run.seed, n))


def _evaluate_policy(run: MismatchRun, name: str, trained: str | None = None) -> dict:
    """The policy ``name`` (saved here as ``trained``, default ``name``) in every case: no noise
    and the mean over the noise realisations (one batched solve per case); the sweep's policies
    nominally and under g = [1.1, 0.9] without noise. Saved as evaluation ``name``."""
    import jax.numpy as jnp

    from ..closed_loop import simulate_batch
    from ..policy_io import load_policy
    from ..studies import _save_times

    if name in SOURCE_POLICIES:
        policy, _ = _source_policy(run, name)
    else:
        policy, _ = load_policy(run.path("policies", trained or name), run.column)
    sweep = name.startswith("sweep/")
    cases = [c for c in study_cases(run.preset) if c.name in _TRACED] if sweep else None
    cases = cases or study_cases(run.preset)
    n_noise = 0 if sweep else run.preset.n_noise
    seq = _sequence(run)
    ts = jnp.asarray(_save_times(seq, 0.5))
    noise = np.concatenate([np.zeros((1, run.column.n_measurements)), _noise(run, n_noise)])
    z0 = jnp.broadcast_to(run.column.initial_state(), (noise.shape[0], run.column.n_states))
    metrics: dict[str, Any] = {
        "cases": {},
        "measurements": list(policy.measurement_names),
        "policy_sha256": _policy_digest(_evaluated_policy(run, name)),
    }
    traces = {"t": np.asarray(ts)}
    for case in cases:
        sol = simulate_batch(
            run.column,
            policy,
            z0,
            seq,
            ts,
            noise=jnp.asarray(noise),
            mismatch=case.mismatch(run.column),
        )
        J = np.asarray(sol.cumulative_objective)
        m = {"no_noise": float(J[0])}
        if n_noise:
            m.update(
                mean_noise=float(J[1:].mean()),
                std_noise=float(J[1:].std(ddof=1)) if n_noise > 1 else 0.0,
                n_noise=n_noise,
            )
        metrics["cases"][case.name] = m
        if case.name in _TRACED:
            traces[f"z_{case.name}"] = np.asarray(sol.zs)[0]
            traces[f"u_{case.name}"] = np.asarray(sol.us)[0]
    return _save_evaluation(run, name, metrics, traces)


#: One NMPC controller per model and worker process (its NLP is built once).
_CONTROLLERS: dict = {}


def _evaluate_nmpc(run: MismatchRun, controller: str, case_name: str, noise: int | None) -> dict:
    """Job: one sampled-data run of an NMPC controller in one case (and noise realisation)."""
    import jax.numpy as jnp

    from ..closed_loop import simulate_sampled
    from ..nmpc import NMPC
    from ..studies import mpc_ekf_controller

    case = {c.name: c for c in study_cases(run.preset)}[case_name]
    col, mismatch = run.column, case.mismatch(run.column)
    # One controller per model and process (simulate_sampled resets it before each run): the
    # NLP is built once for all the runs of the nominal model.
    key = (controller, case_name if controller == "mpc_aware" else None)
    if key not in _CONTROLLERS:
        if controller == "mpc":
            _CONTROLLERS[key] = NMPC(col, sample_time=0.5)
        elif controller == "mpc_aware":
            _CONTROLLERS[key] = NMPC.mismatch_aware(col, mismatch, sample_time=0.5)
        else:
            of = controller == "mpc_ekf_of"
            _CONTROLLERS[key] = mpc_ekf_controller(col, offset_free=of, dt=0.5)
    ctrl = _CONTROLLERS[key]
    eta = None if noise is None else jnp.asarray(_noise(run, noise + 1)[noise])
    res = simulate_sampled(
        col, ctrl, _sequence(run), col.initial_state(), dt=0.5, noise=eta, mismatch=mismatch
    )
    summary = ctrl.summary() if hasattr(ctrl, "summary") else {}
    nmpc = summary.get("nmpc", summary)
    metrics = {
        "J": float(res.cumulative_objective),
        "nmpc_failures": int(nmpc.get("n_failures", 0)) if isinstance(nmpc, dict) else 0,
    }
    traces = {}
    if case_name in _TRACED and noise is None:
        traces = {"t": np.asarray(res.t), "z": np.asarray(res.z), "u": np.asarray(res.u)}
    return _save_evaluation(run, _nmpc_key(controller, case_name, noise), metrics, traces)


def _evaluation_path(run: MismatchRun, key: str) -> str:
    return run.path("evaluations", f"{key}.npz")


def _save_evaluation(run: MismatchRun, key: str, metrics: dict, traces: dict) -> dict:
    path = _evaluation_path(run, key)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with atomic_file(path) as f:
        np.savez(
            f,
            metrics_json=np.asarray(json.dumps(metrics)),
            **{f"trace_{k}": v for k, v in traces.items()},
        )
    return metrics


def _load_evaluation(path: str) -> tuple[dict, dict]:
    with np.load(path, allow_pickle=False) as f:
        metrics = json.loads(str(f["metrics_json"]))
        traces = {k[len("trace_") :]: np.asarray(f[k]) for k in f.files if k.startswith("trace_")}
    if not isinstance(metrics, dict) or not ("J" in metrics or "cases" in metrics):
        raise ValueError("no metrics")
    return metrics, traces


def _evaluated_policy(run: MismatchRun, key: str) -> str | None:
    """The saved policy evaluation ``key`` runs (None for an NMPC's)."""
    if key.startswith("nmpc/"):
        return None
    if key in SOURCE_POLICIES:
        return os.path.join(run.source, "policies", key)
    if key.startswith("sweep/"):
        return run.path("policies", key + "_retrain") if _sweep_selection(run, key) else None
    return run.path("policies", key)


def _policy_digest(path: str | None) -> str | None:
    from ..policy_io import read_metadata

    return None if path is None else read_metadata(path)["leaves_sha256"]


def _evaluation_ready(run: MismatchRun, key: str, redone: set) -> bool:
    """Whether evaluation ``key`` loads and is of the policy saved now (its weights' digest),
    not of one retrained in this run or replaced since (a source policy, too)."""
    path = _evaluation_path(run, key)
    stale = "is of an earlier policy" if key in redone else None
    if stale is None and os.path.exists(path) and not key.startswith("nmpc/"):
        try:
            metrics, _ = _load_evaluation(path)
        except _LOAD_ERRORS:
            pass  # set aside by output_ready
        else:
            if metrics.get("policy_sha256") != _policy_digest(_evaluated_policy(run, key)):
                stale = "is of another policy than the one saved now"
    return output_ready(run, path, _load_evaluation, stale)


def _evaluate_sweep_or_policy(run: MismatchRun, name: str) -> dict:
    """Job: a policy's evaluation; a sweep point with no measurement kept records that."""
    if name.startswith("sweep/"):
        selected = _sweep_selection(run, name)
        if not selected:
            metrics = {"cases": {}, "measurements": [], "policy_sha256": None}
            return _save_evaluation(run, name, metrics, {})
        return _evaluate_policy(run, name, name + "_retrain")
    return _evaluate_policy(run, name)


def load_all(run: MismatchRun) -> dict:
    """Every evaluation of the study: ``{key: (metrics, traces)}``."""
    keys = [_nmpc_key(*r) for r in _nmpc_runs(run)]
    keys += [*SOURCE_POLICIES, *TRAINED_POLICIES, *_sweep_names(run.preset)]
    return {k: _load_evaluation(_evaluation_path(run, k)) for k in keys}
