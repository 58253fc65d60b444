"""The mismatch study: every controller under plant–model mismatch (docs/mismatch_study.md).

:func:`mismatch_study` writes under ``out``, each output before the work that uses it:

1. ``sequences/test.csv`` — the test sequence (seed :data:`~distil_jax.disturbances.TEST_SEED`).
2. ``policies/{sel_robust,reg_robust,offset_free}.eqx`` + ``.json`` — κ_sel and κ_reg retrained
   over a :class:`~distil_jax.MismatchDistribution` of input-gain errors (κ_reg's measurement
   selection done under it; κ_sel robust ends with the polish of :attr:`MismatchPreset.polish`,
   drawn over its gain box), and κ_of (:class:`~distil_jax.OffsetFreePolicy`) trained over the
   same distribution with noise, starting from the study's κ_sel with two integrators on T̄21
   → L_T and T̄5 → V_B and their saturation coupling
   (:func:`~distil_jax.offset_free.offset_free_start`);
   ``policies/sweep/`` — the λ1 sweep's policies, nominal and robust.
3. ``evaluations/`` — each controller on the test sequence in each case.
4. ``results.json``, ``results.md``, ``figures/*.png``.

**Controllers.** κ_mpc (the paper's NMPC, exact state, nominal model); the *mismatch-aware*
NMPC (the same NMPC given the true plant: :meth:`~distil_jax.Mismatch.model`), the best a
controller can do under that mismatch and the reference of every ratio "to aware"; κ_mpc^EKF
and κ_mpc^EKF-OF (docs/estimation.md); κ_all, κ_sel and κ_reg of a finished ``reproduce``
directory (``source``, default ``results/paper``; its region supplies the trainings' initial
states and noise set); and the three policies trained here.

**Cases.** The nominal plant, the input-gain errors of :attr:`MismatchPreset.gains` (the plant
receives g ∘ u) and the parameter mismatches of :attr:`MismatchPreset.param_cases` (a plant
parameter scaled), each from the equimolar state over the test sequence, without noise and (the
policies) as the mean over ``n_noise`` held noise realisations — the first ``n_noise`` of the
paper study's with the same seed, identical for every policy. κ_mpc and the aware NMPC see the
exact state, so noise does not change them; κ_mpc^EKF-OF gets the first ``ekf_n_noise``
realisations in the cases ``ekf_noise_cases`` (each run costs an NMPC solve per sample), κ_mpc^EKF
the nominal plant and g = [1.1, 0.9] without noise.

**Sweep.** For each λ1 of :attr:`MismatchPreset.sweep_l1`, nominal and robust: κ_reg's penalised
phase (its schedule and step size), the measurements with |H| ≥ the threshold kept, and a policy
of κ_reg's width on them trained afresh (``sweep_retrain_schedule`` at κ_sel's step sizes); each
scored nominally and under g = [1.1, 0.9] without noise. The retrain is shorter than κ_reg's,
so the sweep's points are a trade-off curve, not κ_reg itself.

**Running.** The trainings and evaluations are jobs run ``workers`` at a time in one-core
processes (:mod:`distil_jax._workers`), each reading its inputs from ``out`` and writing its
output there; an output that exists and verifies is reused, one that does not is moved to
``out/previous/damaged-<timestamp>/`` and redone, a training resumes from its checkpoint.
``out/mismatch.json`` records the preset, seed and source; the run holds ``<out>.lock``. A
finished directory is refused unless ``force=True`` (its contents are then moved to
``out/previous/<timestamp>/``). No choice is made on the test sequence: the settings are the
paper study's and were chosen on the validation sequence (docs/training.md).
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

from .._io import atomic_write, check_output_dir, output_lock
from .._study_jobs import _LOAD_ERRORS, _set_aside
from .._workers import Job, run_jobs
from ..column import Column
from ..errors import UserInputError, check_seed
from .evaluation import (
    _evaluate_nmpc,
    _evaluate_sweep_or_policy,
    _evaluation_ready,
    load_all,
)
from .plan import (
    _TRAININGS,
    MISMATCH_PRESETS,
    SOURCE_POLICIES,
    TRAINED_POLICIES,
    Case,
    MismatchPreset,
    MismatchRun,
    _nmpc_key,
    _nmpc_runs,
    _sweep_names,
    log,
    study_cases,
    sweep_name,
)
from .training import (
    _policy_ready,
    _set_aside_policy,
    _sweep_selection,
    _train,
    _train_sweep,
    source_digests,
    training_config,
)

__all__ = [
    "MISMATCH_PRESETS",
    "Case",
    "MismatchPreset",
    "MismatchRun",
    "load_all",
    "mismatch_study",
    "study_cases",
    "sweep_name",
    "training_config",
]

# ----------------------------------------------------------------------------- the jobs


def _jobs(run: MismatchRun) -> list[Job]:
    """The jobs whose outputs are missing or were set aside: the trainings (the longest
    first), the NMPC runs, the policies' evaluations once trained."""
    jobs, retrained = [], set()
    for name in _TRAININGS:
        after = "offset_free_warmup" if name == "offset_free" else None
        if after in retrained:  # its start is retrained: so is it
            _set_aside_policy(run, name, "started from an earlier warm-up")
            jobs.append(Job(f"train {name}", _train, (run, name), (f"train {after}",)))
            retrained.add(name)
        elif not _policy_ready(run, name):
            jobs.append(Job(f"train {name}", _train, (run, name)))
            retrained.add(name)
    for name in _sweep_names(run.preset):
        ready = _policy_ready(run, name)
        done = ready and (not _sweep_selection(run, name) or _policy_ready(run, name + "_retrain"))
        if not done:
            jobs.append(Job(f"train {name}", _train_sweep, (run, name)))
            retrained.add(name)
    for controller, case, noise in _nmpc_runs(run):
        key = _nmpc_key(controller, case, noise)
        if not _evaluation_ready(run, key, set()):
            jobs.append(Job(f"evaluate {key}", _evaluate_nmpc, (run, controller, case, noise)))
    for name in (*SOURCE_POLICIES, *TRAINED_POLICIES, *_sweep_names(run.preset)):
        if not _evaluation_ready(run, name, retrained):
            needs = (f"train {name}",) if name in retrained else ()
            jobs.append(Job(f"evaluate {name}", _evaluate_sweep_or_policy, (run, name), needs))
    return jobs


# ----------------------------------------------------------------------------- the directory


def _prepare(
    out: str, preset: MismatchPreset, seed: int, source: str, force: bool, update: bool = False
) -> dict:
    """Create/validate ``out``; returns its state (``mismatch.json``;
    :func:`distil_jax._study_dir.prepare_study_dir`, whose errors it raises). With ``update``, a
    study already in ``out`` is brought up to date instead: to this preset and ``source``, its
    seed and :data:`_EVALUATED_WITH` unchanged."""
    from .._study_dir import prepare_study_dir

    return prepare_study_dir(
        out,
        {"preset": preset.to_json(), "seed": seed, "source": source},
        force,
        state_file="mismatch.json",
        study="mismatch study",
        made_by="the mismatch study",
        update=update,
        evaluated_with=_EVALUATED_WITH,
        may_change=("source",),
    )


#: The preset's settings the evaluations were made with (the sequence, the cases, the noise
#: realisations): an evaluation does not record them, so an update keeps a study only where
#: these are unchanged. Every other setting is the trainings', which each saved policy records.
_EVALUATED_WITH = ("n_changes", "gains", "param_cases", "n_noise", "ekf_n_noise", "ekf_noise_cases")


def _check_checkpoints(run: MismatchRun, state: dict) -> None:
    """Set aside every training checkpoint when the source study is not the one the last run
    read (:func:`~distil_jax.mismatch_study.training.source_digests`), and record it: a
    checkpoint does not say what it was started from. Saved policies and evaluations carry
    their own record."""
    digests = source_digests(run.source)
    if state.get("source_digests") == digests:
        return
    for root, _, files in os.walk(run.path("policies")):
        for f in sorted(files):
            if f.endswith(".ckpt"):
                rel = os.path.relpath(os.path.join(root, f), run.out)
                _set_aside(run, rel, f"may be of another source study than {run.source}")
    state["source_digests"] = digests
    atomic_write(run.path("mismatch.json"), json.dumps(state, indent=2))


def _check_source(source: str, column: Column) -> None:
    """The source study must hold κ_all, κ_sel, κ_reg and its region, all loading."""
    from ..policy_io import load_policy, policy_status
    from ..region import load_region

    missing = [
        n for n in SOURCE_POLICIES if policy_status(os.path.join(source, "policies", n)) != "saved"
    ]
    region = os.path.join(source, "region", "region.npz")
    if missing or not os.path.exists(region):
        what = ", ".join([f"policies/{n}" for n in missing] + ([] if missing else ["region"]))
        raise UserInputError(
            f"source {source} is not a finished reproduce study ({what} missing or damaged); "
            "give the directory of a finished reproduce run (it holds policies/ and region/)."
        )
    for n in SOURCE_POLICIES:
        load_policy(os.path.join(source, "policies", n), column)
    load_region(region, column)


def _write_sequence(run: MismatchRun) -> None:
    from ..disturbances import (
        TEST_SEED,
        SequenceSettings,
        generate_sequence,
        read_disturbances,
        write_disturbances,
    )

    rel = os.path.join("sequences", "test.csv")
    expected = generate_sequence(TEST_SEED, run.column, SequenceSettings(run.preset.n_changes))
    if os.path.exists(run.path(rel)):
        try:
            seq = read_disturbances(run.path(rel))
            if np.array_equal(seq.times, expected.times) and np.array_equal(
                seq.values, expected.values
            ):
                return
            why = f"is not the sequence of seed {TEST_SEED}"
        except _LOAD_ERRORS as err:
            why = f"does not load ({type(err).__name__})"
        _set_aside(run, rel, why)
    write_disturbances(run.path(rel), expected, force=False)


def mismatch_study(
    out: str,
    *,
    quick: bool = False,
    force: bool = False,
    seed: int = 0,
    source: str = os.path.join("results", "paper"),
    progress: bool = True,
    workers: int | None = None,
    update: bool = False,
) -> dict:
    """Run the mismatch study into ``out`` (module doc), resuming an unfinished run there.

    **Arguments:** ``out``: the study's directory; ``quick``: the ``quick`` preset
    (:data:`MISMATCH_PRESETS`); ``force``: start afresh in a finished directory (its contents
    moved to ``out/previous/<timestamp>/``); ``seed``: of the trainings and the noise
    realisations; ``source``: a finished ``reproduce`` directory (κ_all, κ_sel, κ_reg and the
    region); ``progress``: progress meters (one worker only); ``workers``: jobs at a time, each
    in a one-core process (default: the usable cores, at most 2); ``update``: bring the study
    in ``out``, finished or not, up to date with this preset and ``source``: every output still
    of these settings and of the source is kept, the rest redone, the earlier report moved to
    ``out/previous/<timestamp>/`` (docs/mismatch_study.md). A script calling it with
    ``workers > 1`` must do so under ``if __name__ == "__main__":``.

    **Returns** the results dictionary, also written to ``out/results.json``.

    **Raises** UserInputError for a bad seed, ``workers``, ``out`` or ``source``, ``force``
    with ``update``, a directory the run may not use (module doc) or that another run is
    writing, or an update the recorded evaluations cannot be kept for (another seed, sequence,
    case or number of noise realisations).
    """
    from .._study_dir import _check_workers, check_force_update

    check_force_update(force, update)
    check_seed(seed)
    workers = _check_workers(workers)
    if not os.fspath(out).strip():
        raise UserInputError("out must name the study's directory; got an empty path.")
    out = os.path.abspath(os.fspath(out))
    source = os.path.normpath(os.fspath(source))  # recorded as given: a relative one stays so
    check_output_dir(out, what="out")
    column = Column()
    _check_source(source, column)
    preset = MISMATCH_PRESETS["quick" if quick else "full"]
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with output_lock(out, what="out"):
        state = _prepare(out, preset, seed, source, force, update)
        run = MismatchRun(out, source, column, preset, seed, progress and workers == 1)
        tic = time.perf_counter()
        _check_checkpoints(run, state)
        _write_sequence(run)
        run_jobs(_jobs(run), workers, log=log)
        from .report import write_results

        elapsed = state.get("elapsed_seconds", 0.0) + time.perf_counter() - tic
        results = write_results(run, elapsed, state.get("updates"))
        state["elapsed_seconds"] = elapsed
        atomic_write(os.path.join(out, "mismatch.json"), json.dumps(state, indent=2))
    log(f"done in {elapsed / 60:.1f} min: {os.path.join(out, 'results.md')}")
    return results
