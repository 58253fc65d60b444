"""The whole case study as one resumable run (paper §6; docs/studies.md).

:func:`reproduce` writes under ``out`` (the layout of docs/cli.md), each stage's outputs before
the next starts:

1. ``sequences/train.csv``, ``sequences/test.csv`` — the training and test disturbance sequences
   (docs/model.md, Disturbance sequences; seeds :data:`~distil_jax.disturbances.TRAINING_SEED`
   and ``TEST_SEED``).
2. ``region/region.npz`` — the operating region under κ_mpc and its 1000-point discretisation.
3. ``policies/{all_nonoise,all,reg,sel}.eqx`` + ``.json`` — the four trained policies
   (checkpoints ``.ckpt`` beside them while training).
4. ``evaluations/<controller>.npz`` — each controller's studies on the test sequence.
5. ``results.json``, ``results.md``, ``figures/*.png``.

**Resuming.** A stage whose output exists (and loads) is not redone, so an interrupted run picks
up where it stopped — a policy in training resumes from its last checkpoint, bit-identically.
``out/reproduce.json`` records the preset and seed; re-running into a directory made with other
settings is refused. **Never destroying results.** When ``out`` already holds a finished run
(``results.json``), a re-run is refused unless ``force=True``; then the earlier contents are moved
to ``out/previous/<timestamp>/`` (nothing is deleted) and the study starts afresh.

**Presets** (:data:`PRESETS`; docs/training.md, Training, gives the reasons). ``full`` is the
study: 100-change sequences, a 1000-point region, 10000 + 2000 iterations with minibatches of 4,
then 8 (one batched solve each) and the step size decaying from 1e-3 to 1e-4 over the last 2000
iterations (the paper's variance-reducing stage), ≥ 100 noise and 20 extreme-noise realisations.
κ_reg is penalised with λ1 = 0.001 (``reg_l1``) instead of the paper's 0.01, which at this
objective's scale drives every |H| below the selection threshold, for the 2000 + 750 iterations
that λ1 goes with (``reg_schedule``: λ1 and the penalised phase's length set the sparsity
together); the unpenalised retrain on the selected measurements then runs ``schedule``, like every
other policy. results.md states the deviation. ``quick`` (for CI and a first look, labelled as
such in every output) uses 8-change sequences, a 300-point region and 40 + 10 iterations.
"""

from __future__ import annotations

import dataclasses
import datetime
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
    # the sparsity together (λ1 = 1e-3 goes with 2000 + 750 iterations); the unpenalised
    # retrain runs ``schedule`` (module doc).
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


def _log(msg: str) -> None:
    print(f"[reproduce {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def _prepare_dir(out: str, preset: ReproducePreset, seed: int, force: bool) -> dict:
    """Create/validate ``out``; with ``force``, move earlier contents aside. Returns the state."""
    check_output_dir(out, what="out")
    state_path = os.path.join(out, "reproduce.json")
    finished = os.path.exists(os.path.join(out, "results.json"))
    state = None
    if os.path.exists(state_path):
        try:
            with open(state_path) as f:
                state = json.load(f)
        except (OSError, json.JSONDecodeError) as err:
            raise UserInputError(f"{state_path} is unreadable ({err}); use force=True.") from None
    elif os.path.isdir(out) and os.listdir(out) and not force:
        raise UserInputError(
            f"{out} is a non-empty directory not made by `distil-jax reproduce` or reproduce(); "
            "choose another directory (or force=True to move its contents to previous/)."
        )
    same = (
        state is not None and state.get("preset") == preset.to_json() and state.get("seed") == seed
    )
    if force and os.path.isdir(out) and os.listdir(out):
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        backup = os.path.join(out, "previous", stamp)
        os.makedirs(backup)
        for entry in os.listdir(out):
            if entry != "previous":
                shutil.move(os.path.join(out, entry), os.path.join(backup, entry))
        _log(f"earlier contents of {out} moved to {backup}")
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
        state = {
            "preset": preset.to_json(),
            "seed": seed,
            "version": __version__,
            "started": datetime.datetime.now().isoformat(timespec="seconds"),
            "elapsed_seconds": 0.0,
        }
        atomic_write(state_path, json.dumps(state, indent=2))
    elif same:
        _log(f"resuming the unfinished run in {out}")
    return state


def _sequences(out: str, column: Column, preset: ReproducePreset):
    from .disturbances import (
        TEST_SEED,
        TRAINING_SEED,
        SequenceSettings,
        generate_sequence,
        read_disturbances,
        write_disturbances,
    )

    settings = SequenceSettings(n_changes=preset.n_changes)
    seqs = {}
    for name, seed in (("train", TRAINING_SEED), ("test", TEST_SEED)):
        path = os.path.join(out, "sequences", f"{name}.csv")
        if os.path.exists(path):
            seqs[name] = read_disturbances(path)
        else:
            seqs[name] = generate_sequence(seed, column, settings)
            write_disturbances(path, seqs[name], force=False)
            _log(f"wrote {path} ({float(seqs[name].t_end):.1f} min)")
    return seqs["train"], seqs["test"]


def _region(out: str, column: Column, preset: ReproducePreset, train_seq, seed: int, progress):
    from .region import RegionSettings, build_region, load_region, save_region

    path = os.path.join(out, "region", "region.npz")
    if os.path.exists(path):
        return load_region(path, column)
    _log("operating region: NMPC through the training sequence")
    region = build_region(
        column,
        seed=seed,
        sequence=train_seq,
        settings=RegionSettings(n_points=preset.region_points),
        progress=progress,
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


def _train_policy(out, column, name, preset, region, seed, progress):
    from .policy_io import load_policy, policy_paths, save_training_result
    from .training import train

    path = os.path.join(out, "policies", name)
    leaves, meta = policy_paths(path)
    if os.path.exists(leaves) and os.path.exists(meta):
        policy, metadata = load_policy(path, column)
        return policy, metadata
    config = training_config(name, preset)
    ckpt = path + ".ckpt"
    its = config.phase_lengths
    what = f"{its[0]} penalised + {its[1]} retrain" if len(its) == 2 else f"{its[0]}"
    _log(f"training {name} ({what} iterations)")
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
    )
    save_training_result(
        path,
        result,
        column=column,
        extra={
            "region": os.path.join("region", "region.npz"),
            "reproduce_preset": preset.name,
            "train_wall_seconds": time.perf_counter() - tic,
        },
    )
    if os.path.exists(ckpt):
        os.unlink(ckpt)  # the saved policy supersedes it
    return load_policy(path, column)


def _cached_eval(out: str, name: str, compute):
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


def _machine() -> str:
    return f"{platform.machine()}, {os.cpu_count()} cores, {platform.system()} {platform.release()}"


def reproduce(
    out: str,
    *,
    quick: bool = False,
    force: bool = False,
    seed: int = 0,
    progress: bool = True,
    column: Column | None = None,
) -> dict:
    """Run the study into ``out`` (module doc); returns the results dictionary."""
    import jax

    from . import plots
    from .disturbances import plot_disturbances
    from .region import plot_region_violin
    from .report import LABELS, draw_policy_figures, findings, results_markdown
    from .studies import PAPER_SELECTION, PAPER_TABLE5, evaluate_mpc, evaluate_policy, ratios_to_mpc

    check_seed(seed)
    preset = PRESETS["quick" if quick else "full"]
    if not os.fspath(out).strip():
        raise UserInputError("out must name the study's directory; got an empty path.")
    out = os.path.abspath(os.fspath(out))
    state = _prepare_dir(out, preset, seed, force)
    column = Column() if column is None else column
    tic = time.perf_counter()

    train_seq, test_seq = _sequences(out, column, preset)
    region = _region(out, column, preset, train_seq, seed, progress)
    policies, metas = {}, {}
    for name in POLICY_NAMES:
        policies[name], metas[name] = _train_policy(
            out, column, name, preset, region, seed, progress
        )

    _log("evaluating κ_mpc on the test sequence")
    evals = {
        "mpc": _cached_eval(out, "mpc", lambda: evaluate_mpc(column, test_seq, progress=progress))
    }
    for name in POLICY_NAMES:
        _log(f"evaluating {name} on the test sequence")
        evals[name] = _cached_eval(
            out,
            name,
            lambda name=name: evaluate_policy(
                column,
                policies[name],
                test_seq,
                seed=seed,
                n_noise=preset.n_noise,
                n_extreme=preset.n_extreme,
            ),
        )

    mpc_ref = evals["mpc"].metrics["no_noise"]
    controllers = {}
    for name, ev in evals.items():
        m = dict(ev.metrics)
        m["ratio_to_mpc"] = ratios_to_mpc(m, mpc_ref)
        if name in metas:
            m["training"] = metas[name].get("loss_summary", {})
        controllers[name] = m

    # ---------------------------------------------------------------- figures
    fig_dir = os.path.join(out, "figures")
    figs = []
    for seq, fname, title in (
        (test_seq, "disturbances_test.png", "test disturbance sequence"),
        (train_seq, "disturbances_train.png", "training disturbance sequence"),
    ):
        path = os.path.join(fig_dir, fname)
        plot_disturbances(seq, path, column=column, title=title + (" (quick)" if quick else ""))
        figs.append(path)
    path = os.path.join(fig_dir, "region_violin.png")
    plot_region_violin(region, path, column=column)
    figs.append(path)
    for name, ev in evals.items():
        used = list(policies[name].measurement_names) if name in policies else None
        figs += draw_policy_figures(column, name, ev, fig_dir, used=used)
    gain_runs = {
        LABELS[k]: (evals[k].traces["t"], evals[k].traces["z_gain_error"])
        for k in ("mpc", "all", "reg", "sel")
    }
    figs.append(
        plots.save(
            plots.plot_gain_mismatch(
                column, gain_runs, title="input gain error [1.1 L_T, 0.9 V_B]"
            ),
            os.path.join(fig_dir, "gain_error.png"),
        )
    )
    histories = {LABELS[k]: metas[k].get("loss_history", []) for k in POLICY_NAMES}
    figs.append(
        plots.save(plots.plot_loss_curves(histories), os.path.join(fig_dir, "training_loss.png"))
    )
    selected = list(
        metas["reg"].get("extra", {}).get("selected_measurements")
        or policies["reg"].measurement_names
    )
    figs.append(
        plots.save(
            plots.plot_selected_measurements(column, selected, reference=PAPER_SELECTION),
            os.path.join(fig_dir, "reg_selection.png"),
        )
    )

    elapsed = state.get("elapsed_seconds", 0.0) + (time.perf_counter() - tic)
    results = {
        "preset": preset.name,
        "quick": quick,
        "seed": seed,
        "preset_settings": preset.to_json(),
        "controllers": controllers,
        "paper": {"table5": PAPER_TABLE5, "selection": list(PAPER_SELECTION)},
        "selected_measurements": {"reg": selected, "paper": list(PAPER_SELECTION)},
        "deviations": {
            "reg_l1": {
                "used": preset.reg_l1,
                "spec": 0.01,
                "why": "with λ1 = 0.01 every |H| fell to RMSProp's noise floor (< 0.001) and "
                "no measurement was selected (see distil_jax.reproduce)",
            }
        },
        "findings": findings(controllers),
        "figures": [os.path.relpath(f, out) for f in figs],
        "sequences": {
            "train": "sequences/train.csv",
            "test": "sequences/test.csv",
            "test_t_end": float(test_seq.t_end),
        },
        "run": {
            "wall_seconds": elapsed,
            "machine": _machine(),
            "version": __version__,
            "jax": jax.__version__,
            "python": platform.python_version(),
            "finished": datetime.datetime.now().isoformat(timespec="seconds"),
        },
    }
    atomic_write(os.path.join(out, "results.md"), results_markdown(results))
    atomic_write(os.path.join(out, "results.json"), json.dumps(results, indent=2, default=float))
    state["elapsed_seconds"] = elapsed
    atomic_write(os.path.join(out, "reproduce.json"), json.dumps(state, indent=2))
    _log(f"done in {elapsed / 60:.1f} min: {os.path.join(out, 'results.md')}")
    return results
