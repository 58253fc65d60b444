"""The whole case study as one resumable run (paper §6; docs/studies.md, docs/cli.md).

:func:`reproduce` writes under ``out``, each stage's outputs before the next starts:

1. ``sequences/train.csv``, ``sequences/test.csv`` — the training and test disturbance sequences
   (docs/model.md, Disturbance sequences; seeds :data:`~distil_jax.disturbances.TRAINING_SEED`
   and ``TEST_SEED``).
2. ``region/region.npz`` — the operating region under κ_mpc and its discretisation.
3. ``policies/{all_nonoise,all,reg,sel}.eqx`` + ``.json`` — the four trained policies
   (checkpoints ``.ckpt`` beside them while training).
4. ``evaluations/<controller>.npz`` — each controller's studies on the test sequence.
5. ``results.json``, ``results.md``, ``figures/*.png``.

**Resuming.** A stage whose output exists is loaded, not redone; a policy in training resumes
from its last checkpoint, bit-identically. ``out/reproduce.json`` records the preset and seed,
and a run into a directory made with other settings is refused. **Keeping results.** A directory
holding a finished study (``results.json``) is refused unless ``force=True``; then its contents
are moved to ``out/previous/<timestamp>/`` and the study starts afresh.

**Presets** (:data:`PRESETS`; docs/training.md, The study's preset). ``full`` is the study:
100-change sequences, a 1000-point region, 10000 + 2000 iterations with minibatches of 4 then 8,
the step size decaying to 1e-4 over the last stage, 100 noise and 20 extreme-noise realisations.
κ_reg is penalised with λ1 = 0.001 (``reg_l1``) rather than the paper's 0.01, with which no
measurement is selected, for 2000 + 750 iterations (``reg_schedule``); its unpenalised retrain on
the selected measurements runs ``schedule``. results.md states the deviation. ``quick`` (CI and a
first look, labelled in every output) uses 8-change sequences, a 300-point region and 40 + 10
iterations.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import json
import os
import platform
import shutil
import time
from typing import Any

import numpy as np

from ._io import atomic_file, atomic_write, check_output_dir
from ._version import __version__
from .column import Column
from .errors import UserInputError, check_seed

__all__ = ["ReproducePreset", "PRESETS", "reproduce", "POLICY_NAMES"]

POLICY_NAMES = ("all_nonoise", "all", "reg", "sel")


@dataclasses.dataclass(frozen=True)
class ReproducePreset:
    """Sizes of one reproduction (see module doc)."""

    name: str
    n_changes: int = 100
    region_points: int = 1000
    schedule: tuple[tuple[int, int], ...] = ((10000, 4), (2000, 8))
    final_learning_rate: float | None = 1e-4
    n_noise: int = 100
    n_extreme: int = 20
    horizon: float | None = None  # None: the training preset's default
    reg_l1: float = 1e-3  # κ_reg's λ1 (the paper's: 0.01; see the module doc)
    # κ_reg's penalised phase; None = ``schedule``. λ1 and the length of the penalised phase set
    # the sparsity together; the unpenalised retrain runs ``schedule`` (module doc).
    reg_schedule: tuple[tuple[int, int], ...] | None = ((2000, 4), (750, 8))

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["schedule"] = [list(s) for s in self.schedule]
        if self.reg_schedule is not None:
            d["reg_schedule"] = [list(s) for s in self.reg_schedule]
        return d


PRESETS = {
    "full": ReproducePreset("full"),
    "quick": ReproducePreset(
        "quick",
        n_changes=8,
        region_points=300,
        schedule=((40, 1), (10, 2)),
        n_noise=100,
        n_extreme=20,
        reg_schedule=None,
    ),
}


@dataclasses.dataclass(frozen=True)
class _Run:
    """What every stage of one reproduction shares."""

    out: str
    column: Column
    preset: ReproducePreset
    seed: int
    progress: bool


# κ_reg's λ1 against the paper's, as results.json and results.md state it.
_REG_L1_WHY = (
    "with λ1 = 0.01 every |H| fell to RMSProp's noise floor (< 0.001) and "
    "no measurement was selected (see distil_jax.reproduce)"
)


def _log(msg: str) -> None:
    print(f"[reproduce {time.strftime('%H:%M:%S')}] {msg}", flush=True)


# ----------------------------------------------------------------------------- the directory


def _read_state(out: str, force: bool) -> dict | None:
    """``out/reproduce.json`` if there is one; refuses a non-empty directory without it."""
    state_path = os.path.join(out, "reproduce.json")
    if os.path.exists(state_path):
        try:
            with open(state_path) as f:
                return json.load(f)
        except (OSError, json.JSONDecodeError) as err:
            raise UserInputError(f"{state_path} is unreadable ({err}); use force=True.") from None
    if os.path.isdir(out) and os.listdir(out) and not force:
        raise UserInputError(
            f"{out} is a non-empty directory not made by `distil-jax reproduce` or reproduce(); "
            "choose another directory (or force=True to move its contents to previous/)."
        )
    return None


def _move_aside(out: str) -> None:
    """Move everything in ``out`` but ``previous/`` to ``out/previous/<timestamp>/``."""
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    backup = os.path.join(out, "previous", stamp)
    os.makedirs(backup)
    for entry in os.listdir(out):
        if entry != "previous":
            shutil.move(os.path.join(out, entry), os.path.join(backup, entry))
    _log(f"earlier contents of {out} moved to {backup}")


def _new_state(preset: ReproducePreset, seed: int) -> dict:
    return {
        "preset": preset.to_json(),
        "seed": seed,
        "version": __version__,
        "started": datetime.datetime.now().isoformat(timespec="seconds"),
        "elapsed_seconds": 0.0,
    }


def _prepare_dir(out: str, preset: ReproducePreset, seed: int, force: bool) -> dict:
    """Create/validate ``out``; with ``force``, move earlier contents aside. Returns the state.

    **Raises** ``UserInputError`` for a directory not made by :func:`reproduce`, one holding a
    finished study, or an unfinished run with other settings (each unless ``force``).
    """
    check_output_dir(out, what="out")
    finished = os.path.exists(os.path.join(out, "results.json"))
    state = _read_state(out, force)
    same = (
        state is not None and state.get("preset") == preset.to_json() and state.get("seed") == seed
    )
    if force and os.path.isdir(out) and os.listdir(out):
        _move_aside(out)
        state = None
    elif finished:
        raise UserInputError(
            f"{out} already holds a finished study (results.json); use force=True to run again "
            "(the earlier results are kept under previous/)."
        )
    elif state is not None and not same:
        raise UserInputError(
            f"{out} holds an unfinished run with other settings (preset {state['preset']['name']},"
            f" seed {state.get('seed')}); resume it with those settings or use force=True."
        )
    os.makedirs(out, exist_ok=True)
    if state is None:
        state = _new_state(preset, seed)
        atomic_write(os.path.join(out, "reproduce.json"), json.dumps(state, indent=2))
    elif same:
        _log(f"resuming the unfinished run in {out}")
    return state


# ----------------------------------------------------------------------------- the stages


def _sequences(run: _Run):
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
        path = os.path.join(run.out, "sequences", f"{name}.csv")
        if os.path.exists(path):
            seqs[name] = read_disturbances(path)
        else:
            seqs[name] = generate_sequence(seed, run.column, settings)
            write_disturbances(path, seqs[name], force=False)
            _log(f"wrote {path} ({float(seqs[name].t_end):.1f} min)")
    return seqs["train"], seqs["test"]


def _region(run: _Run, train_seq):
    from .region import RegionSettings, build_region, load_region, save_region

    path = os.path.join(run.out, "region", "region.npz")
    if os.path.exists(path):
        return load_region(path, run.column)
    _log("operating region: NMPC through the training sequence")
    region = build_region(
        run.column,
        seed=run.seed,
        sequence=train_seq,
        settings=RegionSettings(n_points=run.preset.region_points),
        progress=run.progress,
    )
    save_region(path, region)
    _log(f"wrote {path}")
    return region


def training_config(name: str, preset: ReproducePreset):
    """The :class:`~distil_jax.training.TrainingConfig` the study trains policy ``name`` with."""
    from .training import preset as training_preset

    overrides: dict[str, Any] = {"schedule": preset.schedule}
    if preset.horizon is not None:
        overrides["horizon"] = preset.horizon
    if preset.final_learning_rate is not None:
        overrides["final_learning_rate"] = preset.final_learning_rate
    if name == "reg":
        overrides["l1"] = preset.reg_l1
        if preset.reg_schedule is not None:
            overrides["schedule"] = preset.reg_schedule
            overrides["retrain_schedule"] = preset.schedule
    return training_preset(name, **overrides)


def _train_policy(run: _Run, name: str, region):
    """Policy ``name`` and its metadata: loaded if saved, else trained (resuming a checkpoint)."""
    from .policy_io import load_policy, policy_status, save_training_result
    from .training import train

    path = os.path.join(run.out, "policies", name)
    # "saved": verified whole; "damaged": load_policy says what is wrong; "unfinished" (leaves
    # without metadata, an interrupted save) and "absent": train, resuming any checkpoint.
    if policy_status(path) in ("saved", "damaged"):
        return load_policy(path, run.column)
    config = training_config(name, run.preset)
    ckpt = path + ".ckpt"
    its = config.phase_lengths
    what = f"{its[0]} penalised + {its[1]} retrain" if len(its) == 2 else f"{its[0]}"
    _log(f"training {name} ({what} iterations)")
    tic = time.perf_counter()
    result = train(
        run.column,
        config,
        region.initial_states,
        seed=run.seed,
        noise_set=region.noise,
        checkpoint_path=ckpt,
        resume=os.path.exists(ckpt),
        progress=run.progress,
    )
    save_training_result(
        path,
        result,
        column=run.column,
        extra={
            "region": os.path.join("region", "region.npz"),
            "reproduce_preset": run.preset.name,
            "train_wall_seconds": time.perf_counter() - tic,
        },
    )
    if os.path.exists(ckpt):
        os.unlink(ckpt)  # the saved policy supersedes it
    return load_policy(path, run.column)


def _cached_eval(out: str, name: str, compute):
    """``evaluations/<name>.npz`` if it exists, else ``compute()`` saved there."""
    from .studies import PolicyEvaluation

    path = os.path.join(out, "evaluations", f"{name}.npz")
    if os.path.exists(path):
        with np.load(path, allow_pickle=False) as f:
            metrics = json.loads(str(f["metrics_json"]))
            traces = {
                k[len("trace_") :]: np.asarray(f[k]) for k in f.files if k.startswith("trace_")
            }
        return PolicyEvaluation(metrics, traces)
    ev = compute()
    with atomic_file(path) as f:
        np.savez(
            f,
            metrics_json=np.asarray(json.dumps(ev.metrics)),
            **{f"trace_{k}": v for k, v in ev.traces.items()},
        )
    return ev


def _evaluations(run: _Run, policies: dict, test_seq) -> dict:
    """Every controller's studies on the test sequence, κ_mpc first."""
    from .studies import evaluate_mpc, evaluate_policy

    _log("evaluating κ_mpc on the test sequence")
    mpc = functools.partial(evaluate_mpc, run.column, test_seq, progress=run.progress)
    evals = {"mpc": _cached_eval(run.out, "mpc", mpc)}
    for name in POLICY_NAMES:
        _log(f"evaluating {name} on the test sequence")
        compute = functools.partial(
            evaluate_policy,
            run.column,
            policies[name],
            test_seq,
            seed=run.seed,
            n_noise=run.preset.n_noise,
            n_extreme=run.preset.n_extreme,
        )
        evals[name] = _cached_eval(run.out, name, compute)
    return evals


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


def _machine() -> str:
    return f"{platform.machine()}, {os.cpu_count()} cores, {platform.system()} {platform.release()}"


def _run_record(elapsed: float) -> dict:
    import jax

    return {
        "wall_seconds": elapsed,
        "machine": _machine(),
        "version": __version__,
        "jax": jax.__version__,
        "python": platform.python_version(),
        "finished": datetime.datetime.now().isoformat(timespec="seconds"),
    }


def _results(run: _Run, *, controllers, selected, figures, test_t_end, elapsed) -> dict:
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
        "run": _run_record(elapsed),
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
) -> dict:
    """Run the study into ``out`` (module doc), resuming an unfinished run there.

    **Arguments:**

    - `out`: the study's directory (created if missing).
    - `quick`: the ``quick`` preset instead of ``full`` (:data:`PRESETS`).
    - `force`: start afresh in a directory holding a finished study, moving its contents to
      ``out/previous/<timestamp>/``.
    - `seed`: the seed of the region's sampling, the training and the noise studies.
    - `progress`: show progress meters.
    - `column`: the plant (default: the paper's :class:`~distil_jax.Column`).

    **Returns** the results dictionary, also written to ``out/results.json``.

    **Raises** ``UserInputError`` for a bad seed or ``out``, or a directory the run may not use
    (module doc).
    """
    from .report import draw_study_figures

    check_seed(seed)
    preset = PRESETS["quick" if quick else "full"]
    if not os.fspath(out).strip():
        raise UserInputError("out must name the study's directory; got an empty path.")
    out = os.path.abspath(os.fspath(out))
    state = _prepare_dir(out, preset, seed, force)
    column = Column() if column is None else column
    run = _Run(out, column, preset, seed, progress)
    tic = time.perf_counter()

    train_seq, test_seq = _sequences(run)
    region = _region(run, train_seq)
    policies, metas = {}, {}
    for name in POLICY_NAMES:
        policies[name], metas[name] = _train_policy(run, name, region)
    evals = _evaluations(run, policies, test_seq)
    controllers = _controllers(evals, metas)
    selected = _selected(policies, metas)
    figs = draw_study_figures(
        column,
        os.path.join(out, "figures"),
        sequences={"train": train_seq, "test": test_seq},
        region=region,
        evals=evals,
        used={k: list(p.measurement_names) for k, p in policies.items()},
        loss_histories={k: metas[k].get("loss_history", []) for k in POLICY_NAMES},
        selected=selected,
        quick=quick,
    )

    elapsed = state.get("elapsed_seconds", 0.0) + (time.perf_counter() - tic)
    results = _results(
        run,
        controllers=controllers,
        selected=selected,
        figures=[os.path.relpath(f, out) for f in figs],
        test_t_end=float(test_seq.t_end),
        elapsed=elapsed,
    )
    _write_results(out, results, state)
    _log(f"done in {elapsed / 60:.1f} min: {os.path.join(out, 'results.md')}")
    return results
