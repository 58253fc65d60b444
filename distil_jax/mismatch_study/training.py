"""The mismatch study's trainings: the robust policies, κ_of and the λ1 sweep, each a job that
writes its policy into the study's directory (:mod:`distil_jax.mismatch_study`)."""

from __future__ import annotations

import dataclasses
import os

from .._study_jobs import _checkpoint_problem, _set_aside, polish_overrides, trained_otherwise
from ..offset_free import default_names
from .plan import SOURCE_POLICIES, MismatchPreset, MismatchRun


def _distribution(preset: MismatchPreset, name: str | None = None):
    """The gain errors policy ``name`` trains over: each input's gain uniform in the preset's
    range (κ_sel robust's or κ_reg robust's own range, where the preset gives one)."""
    from ..mismatch import MismatchDistribution

    own = {"sel_robust": preset.sel_robust_gain_range, "reg_robust": preset.reg_robust_gain_range}
    lo, hi = own.get(name) or preset.gain_range
    return MismatchDistribution(gain_low=(lo, lo), gain_high=(hi, hi))


def training_config(name: str, run: MismatchRun):
    """The :class:`~distil_jax.training.TrainingConfig` policy ``name`` is trained with here
    (``sel_robust``, ``reg_robust``, ``offset_free``, or a sweep point
    ``sweep/l1_<λ1>[_robust]`` / ``sweep/l1_<λ1>[_robust]_retrain``)."""
    from ..reproduce import PRESETS
    from ..reproduce import training_config as polished_config

    def paper_config(policy, preset):
        # The paper study's settings without its polish: this study's own ``polish`` says
        # which of its policies end with one (the sweep's never do).
        cfg = polished_config(policy, preset)
        return dataclasses.replace(cfg, polish_iterations=0, polish_horizon=None)

    def polished(cfg):
        return dataclasses.replace(cfg, **polish_overrides(p, name))

    paper = PRESETS[run.preset.training]
    mismatch = _distribution(run.preset)
    p = run.preset
    if name in ("sel_robust", "reg_robust"):
        base = paper_config(name.split("_")[0], paper)
        sizes = {}
        if p.robust_schedule is not None:
            sizes["schedule"] = p.robust_schedule
        if p.robust_retrain_schedule is not None and base.l1 > 0:
            sizes["retrain_schedule"] = p.robust_retrain_schedule
        cfg = dataclasses.replace(base, preset=name, mismatch=_distribution(p, name), **sizes)
        return polished(cfg)
    if name in ("offset_free", "offset_free_warmup"):
        base = paper_config("sel", paper)
        warmup = name == "offset_free_warmup"
        cfg = dataclasses.replace(
            base,
            preset=name,
            names=default_names(run.column),
            schedule=p.of_warmup_schedule if warmup else p.of_schedule,
            horizon=base.horizon if warmup else p.of_horizon,
            learning_rate=p.of_learning_rate,
            final_learning_rate=None,
            mismatch=mismatch,
        )
        return polished(cfg)
    l1, robust, retrain = _sweep_point(name)
    mm = mismatch if robust else None
    if not retrain:
        base = paper_config("reg", paper)
        return dataclasses.replace(
            base,
            preset="sweep",
            l1=l1,
            retrain=False,
            schedule=p.sweep_schedule or base.schedule,
            retrain_schedule=None,
            retrain_learning_rate=None,
            retrain_final_learning_rate=None,
            mismatch=mm,
        )
    base = paper_config("sel", paper)
    selected = _sweep_selection(run, name[: -len("_retrain")])
    return dataclasses.replace(
        base,
        preset="sweep",
        names=selected,
        width=paper_config("reg", paper).width,
        schedule=p.sweep_retrain_schedule,
        mismatch=mm,
    )


def _sweep_point(name: str) -> tuple[float, bool, bool]:
    """(λ1, robust, retrain) of a sweep policy's name."""
    if not name.startswith("sweep/l1_"):
        raise ValueError(f"unknown policy {name!r} of the mismatch study.")
    rest = name[len("sweep/l1_") :]
    retrain = rest.endswith("_retrain")
    rest = rest.removesuffix("_retrain")
    robust = rest.endswith("_robust")
    return float(rest.removesuffix("_robust")), robust, retrain


def _sweep_selection(run: MismatchRun, penalised: str) -> tuple[str, ...]:
    """The measurements the penalised sweep policy ``penalised`` kept (κ_reg's selection rule;
    empty if none is kept)."""
    from ..policy_io import load_policy
    from ..training.selection import selected_inputs

    policy, meta = load_policy(run.path("policies", penalised), run.column)
    try:
        keep = selected_inputs(policy, float(meta["training_config"]["select_threshold"]))
    except ValueError:  # the elastic net drove every gain below the threshold
        return ()
    return tuple(policy.measurement_names[i] for i in keep)


def source_digests(source: str) -> dict[str, str]:
    """What the study takes from its ``source`` study, by content: the SHA-256 of its region's
    initial states and noise (``region``; what the trainings read, not the file, which also
    holds the region run's timings) and the weights' SHA-256 of each source policy (by name)."""
    import hashlib

    import numpy as np

    from ..policy_io import read_metadata

    h = hashlib.sha256()
    with np.load(os.path.join(source, "region", "region.npz"), allow_pickle=False) as f:
        for key in ("initial_states", "noise"):
            a = np.ascontiguousarray(f[key])
            h.update(f"{key}{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
    out = {"region": h.hexdigest()}
    for name in SOURCE_POLICIES:
        out[name] = read_metadata(os.path.join(source, "policies", name))["leaves_sha256"]
    return out


def source_inputs(run: MismatchRun, name: str) -> dict[str, str]:
    """The parts of the source study (:func:`source_digests`) the training of policy ``name``
    reads: every training its region's initial states and noise, κ_of's warm-up also κ_sel
    (its start)."""
    digests = source_digests(run.source)
    keys = ("region", "sel") if name == "offset_free_warmup" else ("region",)
    return {k: digests[k] for k in keys}


def _source_policy(run: MismatchRun, name: str):
    from ..policy_io import load_policy

    return load_policy(os.path.join(run.source, "policies", name), run.column)


def _policy_ready(run: MismatchRun, name: str) -> bool:
    """Whether policy ``name`` is saved whole, of this run's settings; a damaged or other one is
    set aside, and so is a checkpoint that cannot resume (the training then starts afresh)."""
    from ..policy_io import policy_status, read_metadata

    rel = os.path.join("policies", name)
    status = policy_status(run.path(rel))
    if status == "saved":
        meta = read_metadata(run.path(rel))
        config = training_config(name, run)
        if trained_otherwise(meta["training_config"], meta.get("seed"), config, run.seed):
            status = "other"
        elif meta.get("extra", {}).get("source") != source_inputs(run, name):
            status = "other source"
        else:
            return True
    if status in ("damaged", "other", "other source"):
        why = {
            "damaged": "does not verify",
            "other": "was trained with other settings",
            "other source": f"was trained from another source study than {run.source}",
        }[status]
        _set_aside_policy(run, name, why)
    ckpt = rel + ".ckpt"
    if os.path.exists(run.path(ckpt)):
        why = _checkpoint_problem(run.path(ckpt), training_config(name, run), run.seed)
        if why is not None:
            _set_aside(run, ckpt, why)
    return False


def _set_aside_policy(run: MismatchRun, name: str, why: str) -> None:
    """Move policy ``name``'s files and checkpoint, those that exist, out of the way (logged)."""
    from ..policy_io import policy_paths

    rel = os.path.join("policies", name)
    for part in (*policy_paths(rel), rel + ".ckpt"):
        if os.path.exists(run.path(part)):
            _set_aside(run, part, why)


def _train(run: MismatchRun, name: str) -> float:
    """Job: train policy ``name`` (resuming its checkpoint) and save it; returns the seconds."""
    from .._study_jobs import train_and_save
    from ..offset_free import offset_free_start
    from ..policy_io import load_policy
    from ..region import load_region

    path = run.path("policies", name)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    config = training_config(name, run)
    init = None
    if name == "offset_free_warmup":
        sel = _source_policy(run, "sel")[0]
        init = offset_free_start(sel, run.column, config.names, gain=run.preset.of_gain)
    elif name == "offset_free":
        init = load_policy(run.path("policies", "offset_free_warmup"), run.column)[0]
    return train_and_save(
        run.column,
        config,
        load_region(os.path.join(run.source, "region", "region.npz"), run.column),
        path,
        seed=run.seed,
        progress=run.progress,
        extra={"mismatch_preset": run.preset.name, "source": source_inputs(run, name)},
        policy=init,
    )


def _train_sweep(run: MismatchRun, name: str) -> None:
    """Job: a sweep point: the penalised phase, then (if a measurement is kept) the retrain."""
    if not _policy_ready(run, name):
        _train(run, name)
    if _sweep_selection(run, name) and not _policy_ready(run, name + "_retrain"):
        _train(run, name + "_retrain")
