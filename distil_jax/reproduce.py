"""The whole case study as one resumable run (paper §6; docs/studies.md, docs/cli.md).

:func:`reproduce` writes under ``out``, each output before the work that uses it:

1. ``sequences/train.csv``, ``sequences/test.csv`` — the training and test disturbance sequences
   (docs/model.md, Disturbance sequences; seeds :data:`~distil_jax.disturbances.TRAINING_SEED`
   and ``TEST_SEED``).
2. ``region/region.npz`` — the operating region under κ_mpc and its discretisation.
3. ``policies/{all_nonoise,all,reg,sel}.eqx`` + ``.json`` — the four trained policies
   (checkpoints ``.ckpt`` beside them while training).
4. ``evaluations/<controller>.npz`` — each controller's studies on the test sequence
   (:data:`EVALUATIONS`).
5. ``results.json``, ``results.md``, ``figures/*.png``.

**Side by side.** The region, the trainings and the evaluations are jobs run ``workers`` at a
time in one-core processes (:mod:`distil_jax._workers`): κ_mpc's evaluation beside the region,
then the four trainings two by two (κ_reg, the longest, first), each policy's evaluation once
it is trained, and the output-feedback NMPCs' closed-loop runs two to a job. Every job reads
its inputs from ``out`` and writes its output there, so the results do not depend on
``workers``.

**Resuming.** An output that exists and verifies is reused; one that does not (truncated,
corrupted, or out of date: a sequence other than its seed's, a checkpoint of other settings)
is moved to ``out/previous/damaged-<timestamp>/`` with a logged line and redone; a policy in
training resumes from its last checkpoint, bit-identically. ``out/reproduce.json`` records the
preset and seed; a run into a directory made with other settings, or whose ``reproduce.json``
is damaged, is refused. **One writer:** the run holds the lock ``<out>.lock`` beside the
directory; a second run into it is refused. **Keeping results.** A directory holding a finished
study (``results.json``) is refused unless ``force=True``; then its contents are moved to
``out/previous/<timestamp>/`` and the study starts afresh. **Updating.** With ``update=True``
a study, finished or not, takes this version's preset: the policies trained with other
settings are retrained and re-evaluated, the rest is kept (docs/studies.md, Updating a study).

**Presets** (:data:`PRESETS`; docs/training.md, The study's preset). ``full`` is the study:
100-change sequences, a 1000-point region, 100 noise and 20 extreme-noise realisations. κ_all,
κ_all^no-noise and κ_sel train 3000 + 1000 iterations with minibatches of 4 then 8 at RMSProp's
step size 1e-2 (``learning_rate``), decaying to 1e-4 (``final_learning_rate``) over the last
stage. κ_reg is penalised with λ1 = 0.001 (``reg_l1``) rather than the paper's 0.01, with
which no measurement is selected, for 2000 + 750 iterations (``reg_schedule``) at the step size
1e-3 (``reg_learning_rate``: λ1 is set against RMSProp's noise floor, which grows with the step
size); its unpenalised retrain on the selected measurements runs ``reg_retrain_schedule``
(3000 + 1000) at 1e-2 (``reg_retrain_learning_rate``), decaying to 1e-4. results.md states the
deviation. κ_sel and κ_reg then end with the polish (``polish``: L-BFGS on one fixed sample of
``polish_batch`` = 256 trajectories over ``polish_horizon`` = 40 minutes; 150 iterations for
κ_sel, 50 for κ_reg); κ_all and κ_all^no-noise do not, since polished they ran away under input
gain errors. The choices were made on the validation sequence (docs/training.md, Tuning on the
validation sequence). ``quick`` (CI and a first look, labelled in every output)
uses 8-change sequences, a 300-point region and 40 + 10 iterations for every policy, without the
polish.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

from ._io import atomic_write, check_output_dir, output_lock
from ._study_dir import _check_workers, _run_record, check_force_update, prepare_study_dir
from ._study_jobs import (
    EVALUATIONS,
    POLICY_NAMES,
    REGION,
    EvaluationJob,
    StudyRun,
    evaluation_path,
    load_evaluation,
    load_policies,
    log,
    study_jobs,
    study_sequences,
    training_config,
)
from ._workers import run_jobs
from .column import Column
from .errors import UserInputError, check_seed

__all__ = [
    "EVALUATIONS",
    "EvaluationJob",
    "POLICY_NAMES",
    "PRESETS",
    "ReproducePreset",
    "reproduce",
    "training_config",
]


@dataclasses.dataclass(frozen=True)
class ReproducePreset:
    """Sizes of one reproduction (see module doc)."""

    name: str
    n_changes: int = 100
    region_points: int = 1000
    schedule: tuple[tuple[int, int], ...] = ((3000, 4), (1000, 8))
    learning_rate: float | None = 1e-2  # None: the training preset's default
    final_learning_rate: float | None = 1e-4
    n_noise: int = 100
    n_extreme: int = 20
    ekf_n_noise: int = 10  # noise realisations of κ_mpc^EKF and κ_mpc^EKF-OF (their first)
    horizon: float | None = None  # None: the training preset's default
    reg_l1: float = 1e-3  # κ_reg's λ1 (the paper's: 0.01; see the module doc)
    # κ_reg's penalised phase; None = ``schedule``. λ1 and the length of the penalised phase set
    # the sparsity together (module doc).
    reg_schedule: tuple[tuple[int, int], ...] | None = ((2000, 4), (750, 8))
    # κ_reg's step size (both phases) and its retrain; None = ``learning_rate``, ``schedule``.
    reg_learning_rate: float | None = 1e-3
    reg_retrain_schedule: tuple[tuple[int, int], ...] | None = ((3000, 4), (1000, 8))
    # κ_reg's retrain step size, decaying to ``final_learning_rate``; None = ``reg_learning_rate``.
    reg_retrain_learning_rate: float | None = 1e-2
    # ((policy, L-BFGS iterations), ...): the policies that end with the polish, on one fixed
    # sample of ``polish_batch`` trajectories (TrainingConfig.polish_iterations).
    polish: tuple[tuple[str, int], ...] = ()
    polish_batch: int = 256
    polish_horizon: float | None = None  # None: the training horizon

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        for key in ("schedule", "reg_schedule", "reg_retrain_schedule", "polish"):
            if d[key] is not None:
                d[key] = [list(s) for s in d[key]]
        if not self.polish:  # a study directory made before the polish existed resumes
            del d["polish"], d["polish_batch"], d["polish_horizon"]
        return d


PRESETS = {
    "full": ReproducePreset(
        "full",
        # κ_all and κ_all^no-noise are not polished: polished, they ran away under gain errors
        # of the validation grid (docs/training.md, The polish).
        polish=(("reg", 50), ("sel", 150)),
        polish_horizon=40.0,
    ),
    "quick": ReproducePreset(
        "quick",
        n_changes=8,
        region_points=300,
        schedule=((40, 1), (10, 2)),
        learning_rate=None,
        n_noise=100,
        n_extreme=20,
        ekf_n_noise=2,
        reg_schedule=None,
        reg_learning_rate=None,
        reg_retrain_schedule=None,
        reg_retrain_learning_rate=None,
    ),
}


# κ_reg's λ1 against the paper's, as results.json and results.md state it.
_REG_L1_WHY = (
    "with λ1 = 0.01 every |H| fell to RMSProp's noise floor (< 0.001) and "
    "no measurement was selected (see distil_jax.reproduce)"
)


# ----------------------------------------------------------------------------- the directory


#: The preset's settings the sequences, the region and the evaluations are made with: none of
#: them records its settings, so an update keeps a study only where these are unchanged. The
#: other settings are the trainings', which each saved policy records.
_EVALUATED_WITH = ("n_changes", "region_points", "n_noise", "n_extreme", "ekf_n_noise")


def _prepare_dir(
    out: str, preset: ReproducePreset, seed: int, force: bool, update: bool = False
) -> dict:
    """Create/validate ``out`` for :func:`reproduce` (:func:`prepare_study_dir`)."""
    check_output_dir(out, what="out")
    want = {"preset": preset.to_json(), "seed": seed}
    return prepare_study_dir(
        out,
        want,
        force,
        state_file="reproduce.json",
        study="study",
        update=update,
        evaluated_with=_EVALUATED_WITH,
    )


# ----------------------------------------------------------------------------- the results


def _minibatch_losses(meta: dict) -> list:
    """A policy's minibatch losses: its loss history without the polish's iterations (the
    objective of its one fixed sample, over the polish's own horizon)."""
    history = list(meta.get("loss_history") or [])
    polish = int((meta.get("training_config") or {}).get("polish_iterations", 0))
    return history[: len(history) - polish]


def _controllers(evals: dict, metas: dict) -> dict:
    """Each controller's metrics with its ratios to κ_mpc and (policies) its training summary."""
    from .studies import ratios_to_mpc

    mpc_ref = evals["mpc"].metrics["no_noise"]
    controllers = {}
    for name, ev in evals.items():
        m = dict(ev.metrics)
        m["ratio_to_mpc"] = ratios_to_mpc(m, mpc_ref)
        if name in metas:
            m["training"] = metas[name].get("loss_summary", {})
        controllers[name] = m
    return controllers


def _selected(policies: dict, metas: dict) -> list[str]:
    """κ_reg's selected measurements."""
    return list(
        metas["reg"].get("extra", {}).get("selected_measurements")
        or policies["reg"].measurement_names
    )


# ----------------------------------------------------------------------------- the results


def _results(
    run: StudyRun, *, controllers, selected, figures, test_t_end, elapsed, updates=None
) -> dict:
    """The results dictionary (results.json's content)."""
    from .report import findings
    from .studies import PAPER_SELECTION, PAPER_TABLE5

    return {
        "preset": run.preset.name,
        "quick": run.preset.name == "quick",
        "seed": run.seed,
        "preset_settings": run.preset.to_json(),
        "controllers": controllers,
        "paper": {"table5": PAPER_TABLE5, "selection": list(PAPER_SELECTION)},
        "selected_measurements": {"reg": selected, "paper": list(PAPER_SELECTION)},
        "deviations": {"reg_l1": {"used": run.preset.reg_l1, "spec": 0.01, "why": _REG_L1_WHY}},
        "findings": findings(controllers),
        "figures": figures,
        "sequences": {
            "train": "sequences/train.csv",
            "test": "sequences/test.csv",
            "test_t_end": test_t_end,
        },
        "run": _run_record(elapsed, updates),
    }


def _write_results(out: str, results: dict, state: dict) -> None:
    """results.md, results.json, then the state's elapsed time (the run is finished)."""
    from .report import results_markdown

    atomic_write(os.path.join(out, "results.md"), results_markdown(results))
    atomic_write(os.path.join(out, "results.json"), json.dumps(results, indent=2, default=float))
    state["elapsed_seconds"] = results["run"]["wall_seconds"]
    atomic_write(os.path.join(out, "reproduce.json"), json.dumps(state, indent=2))


def reproduce(
    out: str,
    *,
    quick: bool = False,
    force: bool = False,
    seed: int = 0,
    progress: bool = True,
    column: Column | None = None,
    workers: int | None = None,
    update: bool = False,
) -> dict:
    """Run the study into ``out`` (module doc), resuming an unfinished run there.

    **Arguments:**

    - `out`: the study's directory (created if missing).
    - `quick`: the ``quick`` preset instead of ``full`` (:data:`PRESETS`).
    - `force`: start afresh in a directory holding a finished study, moving its contents to
      ``out/previous/<timestamp>/``.
    - `seed`: the seed of the region's sampling, the training and the noise studies.
    - `progress`: show progress meters (with ``workers=1``; the workers show none).
    - `column`: the plant (default: the paper's :class:`~distil_jax.Column`).
    - `workers`: how many jobs run at a time, each in a one-core process (default: the number
      of usable cores, at most 2; 1: all in this process). The results do not depend on it.
      The workers are spawned processes: a script calling ``reproduce`` with ``workers > 1``
      must do so under ``if __name__ == "__main__":``.
    - `update`: bring the study in ``out``, finished or not, up to date with this version's
      preset: every policy still of its training settings is kept with its evaluations, the
      rest retrained and re-evaluated, the earlier report moved to ``out/previous/<timestamp>/``
      (docs/studies.md, Updating a study). The seed and the preset's sequence, region and
      evaluation sizes (:data:`_EVALUATED_WITH`) must be those recorded.

    **Returns** the results dictionary, also written to ``out/results.json``.

    **Raises** ``UserInputError`` for a bad seed, ``workers`` or ``out``, ``force`` with
    ``update``, a directory the run may not use (module doc), one another run is writing, or an
    update whose kept outputs could be of other settings.
    """
    check_force_update(force, update)
    check_seed(seed)
    workers = _check_workers(workers)
    preset = PRESETS["quick" if quick else "full"]
    if not os.fspath(out).strip():
        raise UserInputError("out must name the study's directory; got an empty path.")
    out = os.path.abspath(os.fspath(out))
    check_output_dir(out, what="out")
    os.makedirs(os.path.dirname(out), exist_ok=True)  # checked: creatable; the lock goes there
    with output_lock(out, what="out"):
        state = _prepare_dir(out, preset, seed, force, update)
        column = Column() if column is None else column
        run = StudyRun(out, column, preset, seed, progress)
        tic = time.perf_counter()
        train_seq, test_seq = study_sequences(run)
        jobs = study_jobs(run)
        if workers > 1:  # one meter per worker would interleave; the log says what runs
            jobs = [dataclasses.replace(j, args=_quiet(j.args)) for j in jobs]
        run_jobs(jobs, workers, log=log)
        results = _finish(
            run, train_seq, test_seq, state.get("elapsed_seconds", 0.0), tic, state.get("updates")
        )
        _write_results(out, results, state)
    minutes = results["run"]["wall_seconds"] / 60
    log(f"done in {minutes:.1f} min: {os.path.join(out, 'results.md')}")
    return results


def _quiet(args: tuple) -> tuple:
    return tuple(
        dataclasses.replace(a, progress=False) if isinstance(a, StudyRun) else a for a in args
    )


def _finish(
    run: StudyRun, train_seq, test_seq, elapsed_before: float, tic: float, updates=None
) -> dict:
    """Every output loaded, the figures drawn; returns the results dictionary (``updates``: the
    state's record of the study's updates, if any)."""
    from .region import load_region
    from .report import draw_study_figures

    region = load_region(run.path(REGION), run.column)
    policies, metas = load_policies(run)
    evals = {job.name: load_evaluation(evaluation_path(run, job.name)) for job in EVALUATIONS}
    controllers = _controllers(evals, metas)
    selected = _selected(policies, metas)
    figs = draw_study_figures(
        run.column,
        run.path("figures"),
        sequences={"train": train_seq, "test": test_seq},
        region=region,
        evals=evals,
        used={k: list(p.measurement_names) for k, p in policies.items()},
        loss_histories={k: _minibatch_losses(metas[k]) for k in POLICY_NAMES},
        selected=selected,
        quick=run.preset.name == "quick",
    )
    return _results(
        run,
        controllers=controllers,
        selected=selected,
        figures=[os.path.relpath(f, run.out) for f in figs],
        test_t_end=float(test_seq.t_end),
        elapsed=elapsed_before + (time.perf_counter() - tic),
        updates=updates,
    )
