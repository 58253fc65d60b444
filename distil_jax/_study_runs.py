"""Evaluations made of independent closed-loop runs, run as several jobs of a study
(:class:`EvaluationRuns`; docs/studies.md): each run saved as ``evaluations/<name>.runs/<i>.npz``
so that a resume keeps it, the runs put together once all are done. The output-feedback NMPCs'
evaluations are the study's (:func:`ekf_runs`)."""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import shutil
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from ._io import atomic_file
from ._workers import Job

if TYPE_CHECKING:
    from ._study_jobs import EvaluationJob, StudyRun

__all__ = ["EvaluationRuns", "ekf_runs", "load_run"]


@dataclasses.dataclass(frozen=True)
class EvaluationRuns:
    """An evaluation that needs no policy, made of independent closed-loop runs, done as jobs of
    ``per_job`` runs so that the long ones fill both cores; each run is saved as
    ``evaluations/<name>.runs/<i>.npz`` and the runs are put together once all are done.

    ``count(run)``: how many runs; ``runs(run, test_sequence, indices)``: those runs, each a
    dict of arrays and JSON values; ``combine(runs, seconds)``: the
    :class:`~distil_jax.studies.PolicyEvaluation` of all of them, in order (``seconds``: their
    wall time in all). Each must be a module-level function (they run in worker processes).
    A run does not depend on the others, so the evaluation is the one a single job makes.
    """

    count: Callable[[StudyRun], int]
    runs: Callable[..., list[dict]]
    combine: Callable[..., Any]
    per_job: int = 2


def _ekf_count(run: StudyRun) -> int:
    return run.preset.ekf_n_noise + 2  # no noise, the realisations, the gain error


def _ekf_runs(run: StudyRun, sequence, indices, *, offset_free: bool) -> list[dict]:
    from .studies import mpc_ekf_cases, mpc_ekf_runs

    cases = mpc_ekf_cases(run.column, n_noise=run.preset.ekf_n_noise, seed=run.seed)
    return mpc_ekf_runs(run.column, sequence, [cases[i] for i in indices], offset_free=offset_free)


def _ekf_combine(runs: list[dict], seconds: float, *, offset_free: bool):
    from .studies import mpc_ekf_evaluation

    return mpc_ekf_evaluation(runs, offset_free, 1, seconds)


def ekf_runs(offset_free: bool) -> EvaluationRuns:
    """κ_mpc^EKF(-OF)'s runs (:func:`~distil_jax.studies.mpc_ekf_cases`), as
    :class:`EvaluationRuns`."""
    return EvaluationRuns(
        _ekf_count,
        functools.partial(_ekf_runs, offset_free=offset_free),
        functools.partial(_ekf_combine, offset_free=offset_free),
    )


def _runs_dir(name: str) -> str:
    """The directory (relative to the study's) of evaluation ``name``'s saved runs."""
    return os.path.join("evaluations", f"{name}.runs")


def _run_path(run: StudyRun, name: str, i: int) -> str:
    return run.path(_runs_dir(name), f"{i}.npz")


def _save_run(path: str, result: dict) -> None:
    """One run of an :class:`EvaluationRuns`: its arrays, and its other values as JSON."""
    arrays = {k: np.asarray(v) for k, v in result.items() if hasattr(v, "shape")}
    info = {k: v for k, v in result.items() if k not in arrays}
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with atomic_file(path) as f:
        np.savez(
            f,
            info_json=np.asarray(json.dumps(info)),
            **{f"array_{k}": v for k, v in arrays.items()},
        )


def load_run(path: str) -> dict:
    """The run saved at ``path`` (:func:`_save_run`)."""
    with np.load(path, allow_pickle=False) as f:
        info = json.loads(str(f["info_json"]))
        arrays = {k[len("array_") :]: np.asarray(f[k]) for k in f.files if k.startswith("array_")}
    if not isinstance(info, dict):
        raise ValueError("no run record")
    return {**info, **arrays}


def _evaluate_runs(run: StudyRun, job: EvaluationJob, indices: tuple[int, ...]) -> None:
    """Job: runs ``indices`` of ``job``'s evaluation, each saved with its share of the job's
    wall seconds."""
    from ._study_jobs import _read_sequence  # it imports this module

    tic = time.perf_counter()
    results = job.runs.runs(run, _read_sequence(run, "test"), list(indices))
    each = (time.perf_counter() - tic) / len(indices)
    for i, result in zip(indices, results, strict=True):
        _save_run(_run_path(run, job.name, i), {**result, "job_seconds": each})


def _combine_runs(run: StudyRun, job: EvaluationJob) -> None:
    """Job: ``job``'s evaluation from its saved runs, saved; the runs are then removed."""
    from ._study_jobs import _save_evaluation  # it imports this module

    runs = [load_run(_run_path(run, job.name, i)) for i in range(job.runs.count(run))]
    _save_evaluation(run, job.name, job.runs.combine(runs, sum(r["job_seconds"] for r in runs)))
    shutil.rmtree(run.path(_runs_dir(job.name)))


def _runs_jobs(run: StudyRun, job: EvaluationJob) -> list[Job]:
    """The jobs of ``job``'s runs not saved, ``job.runs.per_job`` consecutive runs a job."""
    from ._study_jobs import output_ready  # it imports this module

    missing = [
        i
        for i in range(job.runs.count(run))
        if not output_ready(run, _run_path(run, job.name, i), load_run)
    ]
    step = job.runs.per_job
    chunks = [tuple(missing[k : k + step]) for k in range(0, len(missing), step)]
    return [
        Job(f"evaluate {job.name} runs {'-'.join(map(str, c))}", _evaluate_runs, (run, job, c))
        for c in chunks
    ]
