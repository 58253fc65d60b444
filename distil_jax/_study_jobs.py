"""The study's jobs: each output of :func:`~distil_jax.reproduce.reproduce`, verified or redone.

For every output (the sequences, the region, the policies and their checkpoints, the
evaluations) this module says whether the file in the study's directory can be reused — it loads
and verifies, and is of this run's settings — and, if not, moves it to
``out/previous/damaged-<timestamp>/`` (logged) and makes the job that redoes it
(:class:`~distil_jax._workers.Job`). The jobs read their inputs from the directory and write
their outputs there, so that they can run in worker processes (docs/studies.md).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import shutil
import time
import zipfile
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from ._io import atomic_file
from ._study_runs import EvaluationRuns, _combine_runs, _runs_dir, _runs_jobs, ekf_runs
from ._workers import Job
from .column import Column
from .errors import UserInputError

if TYPE_CHECKING:
    from .reproduce import ReproducePreset

__all__ = [
    "EVALUATIONS",
    "REGION",
    "POLICY_NAMES",
    "EvaluationJob",
    "StudyRun",
    "evaluation_path",
    "load_evaluation",
    "load_policies",
    "log",
    "stamp",
    "study_jobs",
    "study_sequences",
    "training_config",
]

POLICY_NAMES = ("all_nonoise", "all", "reg", "sel")
#: The order the trainings start in: the longest (κ_reg: a penalised phase, then a retrain) first.
_TRAINING_ORDER = ("reg", "sel", "all", "all_nonoise")
#: What a file that does not load can raise (a truncated .npz: BadZipFile or EOFError).
_LOAD_ERRORS = (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile)


@dataclasses.dataclass(frozen=True)
class StudyRun:
    """What every stage of one reproduction shares (pickled into the worker processes)."""

    out: str
    column: Column
    preset: ReproducePreset
    seed: int
    progress: bool

    def path(self, *parts: str) -> str:
        return os.path.join(self.out, *parts)

    def log(self, msg: str) -> None:
        log(msg)


def log(msg: str) -> None:
    print(f"[reproduce {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def stamp() -> str:
    return datetime.datetime.now().strftime("%Y%m%d-%H%M%S")


def _set_aside(run: StudyRun, rel: str, why: str) -> None:
    """Move the output ``out/rel`` that cannot be reused to ``out/previous/damaged-<timestamp>/``
    (logged with the study's name by ``run.log``; it is redone)."""
    target = run.path("previous", f"damaged-{stamp()}", rel)
    n = 1
    while os.path.exists(target):
        target, n = run.path("previous", f"damaged-{stamp()}-{n}", rel), n + 1
    os.makedirs(os.path.dirname(target), exist_ok=True)
    os.replace(run.path(rel), target)
    run.log(f"{rel} {why}: moved to {os.path.relpath(target, run.out)}; it is redone")


# ----------------------------------------------------------------------------- the sequences


def study_sequences(run: StudyRun):
    """The training and test sequences: generated from their seeds; the files are written if
    missing, set aside and rewritten if they do not hold the same sequence. Returns them as
    read back from the files (what every job reads)."""
    from .disturbances import (
        TEST_SEED,
        TRAINING_SEED,
        SequenceSettings,
        generate_sequence,
        read_disturbances,
        write_disturbances,
    )

    settings = SequenceSettings(n_changes=run.preset.n_changes)
    seqs = {}
    for name, seed in (("train", TRAINING_SEED), ("test", TEST_SEED)):
        rel = os.path.join("sequences", f"{name}.csv")
        expected = generate_sequence(seed, run.column, settings)
        if os.path.exists(run.path(rel)):
            try:
                seq = read_disturbances(run.path(rel))
                same = np.array_equal(seq.times, expected.times) and np.array_equal(
                    seq.values, expected.values
                )
            except _LOAD_ERRORS as err:
                _set_aside(run, rel, f"does not load ({type(err).__name__})")
            else:
                if same:
                    seqs[name] = seq
                    continue
                _set_aside(run, rel, f"is not the sequence of seed {seed}")
        write_disturbances(run.path(rel), expected, force=False)
        log(f"wrote {run.path(rel)} ({float(expected.t_end):.1f} min)")
        seqs[name] = read_disturbances(run.path(rel))
    return seqs["train"], seqs["test"]


def _read_sequence(run: StudyRun, name: str):
    from .disturbances import read_disturbances

    return read_disturbances(run.path("sequences", f"{name}.csv"))


# ----------------------------------------------------------------------------- the region

REGION = os.path.join("region", "region.npz")


def _region_ready(run: StudyRun) -> bool:
    """Whether ``region/region.npz`` loads; a file that does not is set aside."""
    from .region import load_region

    if not os.path.exists(run.path(REGION)):
        return False
    try:
        load_region(run.path(REGION), run.column)
    except _LOAD_ERRORS as err:
        _set_aside(run, REGION, f"does not load ({type(err).__name__})")
        return False
    return True


def _build_region(run: StudyRun) -> None:
    """Job: the operating region under κ_mpc through the training sequence."""
    from .region import RegionSettings, build_region, save_region

    region = build_region(
        run.column,
        seed=run.seed,
        sequence=_read_sequence(run, "train"),
        settings=RegionSettings(n_points=run.preset.region_points),
        progress=run.progress,
    )
    save_region(run.path(REGION), region)


# ----------------------------------------------------------------------------- the policies


def training_config(name: str, preset: ReproducePreset):
    """The :class:`~distil_jax.training.TrainingConfig` the study trains policy ``name`` with."""
    from .training import preset as training_preset

    overrides: dict[str, Any] = {"schedule": preset.schedule}
    if preset.horizon is not None:
        overrides["horizon"] = preset.horizon
    if preset.learning_rate is not None:
        overrides["learning_rate"] = preset.learning_rate
    if preset.final_learning_rate is not None:
        overrides["final_learning_rate"] = preset.final_learning_rate
    if name == "reg":
        overrides["l1"] = preset.reg_l1
        if preset.reg_learning_rate is not None:
            overrides["learning_rate"] = preset.reg_learning_rate
        if preset.reg_schedule is not None:
            overrides["schedule"] = preset.reg_schedule
            overrides["retrain_schedule"] = preset.reg_retrain_schedule or preset.schedule
        if preset.reg_retrain_learning_rate is not None:
            overrides["retrain_learning_rate"] = preset.reg_retrain_learning_rate
    overrides.update(polish_overrides(preset, name))
    return training_preset(name, **overrides)


def polish_overrides(preset, name: str) -> dict[str, Any]:
    """The :class:`~distil_jax.training.TrainingConfig` fields that give policy ``name`` the
    polish of a study's ``preset`` (its ``polish``, ``polish_batch``, ``polish_horizon``);
    empty when the preset does not polish it."""
    iterations = dict(preset.polish).get(name, 0)
    if not iterations:
        return {}
    return {
        "polish_iterations": iterations,
        "polish_batch": preset.polish_batch,
        "polish_horizon": preset.polish_horizon,
    }


def _policy_ready(run: StudyRun, name: str) -> bool:
    """Whether policy ``name`` is saved whole, trained with this run's settings and seed; a
    damaged or other one is set aside, and so is a checkpoint that does not verify or was
    written by other settings (the training then starts afresh)."""
    from .policy_io import policy_paths, policy_status, read_metadata

    rel = os.path.join("policies", name)
    status = policy_status(run.path(rel))
    if status == "saved":
        meta = read_metadata(run.path(rel))
        config = training_config(name, run.preset)
        if not trained_otherwise(meta["training_config"], meta.get("seed"), config, run.seed):
            return True
        status = "other"  # an update changed the preset's training settings
    if status in ("damaged", "other"):  # "damaged": tampered with or corrupted after it was saved
        why = "does not verify" if status == "damaged" else "was trained with other settings"
        for part in policy_paths(rel):
            if os.path.exists(run.path(part)):
                _set_aside(run, part, why)
    ckpt = rel + ".ckpt"
    if os.path.exists(run.path(ckpt)):
        why = _checkpoint_problem(run.path(ckpt), training_config(name, run.preset), run.seed)
        if why is not None:
            _set_aside(run, ckpt, why)
    return False


def trained_otherwise(saved_config: dict, saved_seed, config, seed: int) -> bool:
    """Whether a saved policy or checkpoint, of training config ``saved_config`` (its JSON) and
    seed ``saved_seed``, was made with other settings than ``config`` and ``seed``."""
    from .training import TrainingConfig

    saved = TrainingConfig.from_json(saved_config).to_json()
    return saved != config.to_json() or saved_seed != seed


def _checkpoint_problem(path: str, config, seed: int) -> str | None:
    """Why the checkpoint at ``path`` cannot resume a run of ``config`` and ``seed``, or None."""
    from .training.checkpoint import read

    try:
        header, _ = read(path)  # its checksum verified
        other = trained_otherwise(header["config"], header.get("seed"), config, seed)
    except (*_LOAD_ERRORS, UserInputError) as err:
        return f"does not verify ({type(err).__name__})"
    return "was written by other training settings" if other else None


def train_and_save(
    column, config, region, path: str, *, seed: int, progress, extra: dict, policy=None
) -> float:
    """Train ``config`` on ``region``'s initial states and noise (from ``policy`` if given),
    resuming ``path``.ckpt, and save the result at ``path`` with ``extra`` and the training's
    wall seconds; the checkpoint is then removed. Returns the seconds."""
    from .policy_io import save_training_result
    from .training import train

    ckpt = path + ".ckpt"
    tic = time.perf_counter()
    result = train(
        column,
        config,
        region.initial_states,
        seed=seed,
        noise_set=region.noise,
        checkpoint_path=ckpt,
        resume=os.path.exists(ckpt),
        progress=progress,
        policy=policy,
    )
    seconds = time.perf_counter() - tic
    extra = {**extra, "train_wall_seconds": seconds}
    save_training_result(path, result, plant=column, extra=extra)
    if os.path.exists(ckpt):
        os.unlink(ckpt)  # the saved policy supersedes it
    return seconds


def _train_policy(run: StudyRun, name: str) -> float:
    """Job: train policy ``name`` (resuming its checkpoint) and save it; returns the seconds."""
    from .region import load_region

    return train_and_save(
        run.column,
        training_config(name, run.preset),
        load_region(run.path(REGION), run.column),
        run.path("policies", name),
        seed=run.seed,
        progress=run.progress,
        extra={"region": REGION, "reproduce_preset": run.preset.name},
    )


def load_policies(run: StudyRun) -> tuple[dict, dict]:
    from .policy_io import load_policy

    policies, metas = {}, {}
    for name in POLICY_NAMES:
        policies[name], metas[name] = load_policy(run.path("policies", name), run.column)
    return policies, metas


# ----------------------------------------------------------------------------- the evaluations


@dataclasses.dataclass(frozen=True)
class EvaluationJob:
    """One controller's studies on the test sequence, saved as ``evaluations/<name>.npz``.

    ``evaluate(run, test_sequence, policy)`` returns a
    :class:`~distil_jax.studies.PolicyEvaluation`; ``policy`` is the trained policy named
    ``policy`` (None if none is needed). ``evaluate`` must be a module-level function (it runs
    in a worker process). An evaluation of several long runs gives ``runs``
    (:class:`EvaluationRuns`) instead. ``early``: an evaluation that needs no policy starts
    before the trainings (κ_mpc's, beside the region), or, if False, after them (the longer
    ones, so that the trainings start first).
    """

    name: str
    evaluate: Callable[..., Any] | None
    policy: str | None = None
    early: bool = True
    runs: EvaluationRuns | None = None


def _evaluate_mpc(run: StudyRun, sequence, policy):
    from .studies import evaluate_mpc

    return evaluate_mpc(run.column, sequence, progress=run.progress)


def _ekf_job(name: str, offset_free: bool) -> EvaluationJob:
    """κ_mpc^EKF(-OF)'s evaluation (:func:`~distil_jax.studies.evaluate_mpc_ekf`), its runs
    two at a time."""
    return EvaluationJob(name, None, early=False, runs=ekf_runs(offset_free))


def _evaluate_nn(run: StudyRun, sequence, policy):
    from .studies import evaluate_policy

    return evaluate_policy(
        run.column,
        policy,
        sequence,
        seed=run.seed,
        n_noise=run.preset.n_noise,
        n_extreme=run.preset.n_extreme,
    )


#: The evaluations of the study, κ_mpc first (the reference of every ratio); results.json lists
#: the controllers in this order.
EVALUATIONS: tuple[EvaluationJob, ...] = (
    EvaluationJob("mpc", _evaluate_mpc),
    _ekf_job("mpc_ekf", offset_free=False),
    _ekf_job("mpc_ekf_of", offset_free=True),
    *(EvaluationJob(name, _evaluate_nn, policy=name) for name in POLICY_NAMES),
)


def evaluation_path(run: StudyRun, name: str) -> str:
    return run.path("evaluations", f"{name}.npz")


def load_evaluation(path: str):
    """The :class:`~distil_jax.studies.PolicyEvaluation` saved at ``path``."""
    from .studies import PolicyEvaluation

    with np.load(path, allow_pickle=False) as f:
        metrics = json.loads(str(f["metrics_json"]))
        traces = {k[len("trace_") :]: np.asarray(f[k]) for k in f.files if k.startswith("trace_")}
    if not isinstance(metrics, dict) or not isinstance(metrics.get("no_noise"), int | float):
        raise ValueError("no metrics")
    return PolicyEvaluation(metrics, traces)


def output_ready(run, path: str, load: Callable[[str], Any], stale: str | None = None) -> bool:
    """Whether the output at ``path`` exists, loads with ``load`` and is not ``stale`` (the
    reason it is out of date, or None); one that does not load or is stale is set aside."""
    if not os.path.exists(path):
        return False
    rel = os.path.relpath(path, run.out)
    try:
        load(path)
    except _LOAD_ERRORS as err:
        _set_aside(run, rel, f"does not load ({type(err).__name__})")
        return False
    if stale is not None:
        _set_aside(run, rel, stale)
        return False
    return True


def _evaluation_ready(run: StudyRun, job: EvaluationJob, retrained: set) -> bool:
    """Whether ``job``'s saved evaluation loads and its policy is not retrained in this run;
    one that does not load, or is of an earlier policy, is set aside."""
    stale = f"is of an earlier {job.policy} policy" if job.policy in retrained else None
    return output_ready(run, evaluation_path(run, job.name), load_evaluation, stale)


def _evaluate(run: StudyRun, job: EvaluationJob) -> None:
    """Job: ``job``'s evaluation on the test sequence, saved."""
    from .policy_io import load_policy

    policy = None
    if job.policy is not None:
        policy, _ = load_policy(run.path("policies", job.policy), run.column)
    _save_evaluation(run, job.name, job.evaluate(run, _read_sequence(run, "test"), policy))


def _save_evaluation(run: StudyRun, name: str, ev) -> None:
    with atomic_file(evaluation_path(run, name)) as f:
        np.savez(
            f,
            metrics_json=np.asarray(json.dumps(ev.metrics)),
            **{f"trace_{k}": v for k, v in ev.traces.items()},
        )


# ----------------------------------------------------------------------------- the jobs


def study_jobs(run: StudyRun) -> list[Job]:
    """The jobs whose outputs are missing or were set aside, in the order they start when ready:
    the region and κ_mpc's evaluation, the trainings, the evaluations that need no policy but
    take long (the output-feedback NMPCs), the policies' evaluations."""
    region = [] if _region_ready(run) else [Job("region", _build_region, (run,))]
    retrained = [name for name in _TRAINING_ORDER if not _policy_ready(run, name)]
    trainings = [
        Job(f"train {name}", _train_policy, (run, name), tuple(j.name for j in region))
        for name in retrained
    ]
    now, later, after = [], [], []
    for job in EVALUATIONS:
        if _evaluation_ready(run, job, set(retrained)):
            if job.runs is not None and os.path.isdir(run.path(_runs_dir(job.name))):
                shutil.rmtree(run.path(_runs_dir(job.name)))  # left by an interrupted combine
            continue
        needs = (f"train {job.policy}",) if job.policy in retrained else ()
        queue = after if needs else now if job.early else later
        if job.runs is None:
            queue.append(Job(f"evaluate {job.name}", _evaluate, (run, job), needs))
        else:
            parts = _runs_jobs(run, job)
            combine = Job(
                f"evaluate {job.name}", _combine_runs, (run, job), tuple(p.name for p in parts)
            )
            queue += [*parts, combine]
    return [*region, *now, *trainings, *later, *after]
