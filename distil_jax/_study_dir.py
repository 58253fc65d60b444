"""A study's directory: its state file, resuming, ``force`` and ``update``, and the run record
results.json gives (docs/studies.md). Shared by :func:`~distil_jax.reproduce.reproduce` and
:func:`~distil_jax.mismatch_study.mismatch_study`."""

from __future__ import annotations

import datetime
import json
import os
import platform
import shutil

from ._io import atomic_write
from ._study_jobs import log, stamp
from ._version import __version__
from ._workers import default_workers
from .errors import UserInputError

__all__ = ["check_force_update", "prepare_study_dir", "update_note"]


def _read_state(
    out: str,
    force: bool,
    state_file: str = "reproduce.json",
    made_by: str = "`distil-jax reproduce` or reproduce()",
) -> dict | None:
    """``out/<state_file>`` if there is one; refuses a damaged one, and a non-empty directory
    without it (each unless ``force``; ``made_by`` names the study in the message)."""
    state_path = os.path.join(out, state_file)
    if os.path.exists(state_path):
        try:
            with open(state_path) as f:
                state = json.load(f)
            if not isinstance(state, dict) or not isinstance(state.get("preset"), dict):
                raise ValueError("no preset recorded")
            if not isinstance(state.get("elapsed_seconds", 0.0), int | float):
                raise ValueError("elapsed_seconds is not a number")
            return state
        except (OSError, ValueError) as err:
            if force:
                return None
            raise UserInputError(
                f"{state_path} is damaged ({err}): it records the run's settings, so the run "
                "cannot resume; use force=True to start afresh (the earlier contents are moved "
                "to previous/)."
            ) from None
    if os.path.isdir(out) and os.listdir(out) and not force:
        raise UserInputError(
            f"{out} is a non-empty directory not made by {made_by}; choose another "
            "directory (or force=True to move its contents to previous/)."
        )
    return None


def _move_aside(out: str) -> None:
    """Move everything in ``out`` but ``previous/`` to ``out/previous/<timestamp>/``."""
    backup = os.path.join(out, "previous", stamp())
    os.makedirs(backup)
    for entry in os.listdir(out):
        if entry != "previous":
            shutil.move(os.path.join(out, entry), os.path.join(backup, entry))
    log(f"earlier contents of {out} moved to {backup}")


def prepare_study_dir(
    out: str,
    want: dict,
    force: bool,
    *,
    state_file: str,
    study: str,
    made_by: str = "`distil-jax reproduce` or reproduce()",
    update: bool = False,
    evaluated_with: tuple[str, ...] = (),
    may_change: tuple[str, ...] = (),
) -> dict:
    """Create/validate a study's directory ``out``; with ``force``, move earlier contents aside.

    ``want``: the settings a resume must match (recorded in ``out/<state_file>``, with the
    version, start time and elapsed seconds); ``study`` and ``made_by`` name the study in
    messages. With ``update``, a study already in ``out``, finished or not, is moved to
    ``want`` instead (:func:`_prepare_update`; ``evaluated_with``: the preset's keys its
    outputs do not record, which must not change; ``may_change``: the keys of ``want`` besides
    the preset that may). Returns the state, new, resumed or updated.

    **Raises** ``UserInputError`` for a directory not made by the study, one holding a finished
    study (``results.json``), an unfinished run with other settings or a damaged state file
    (each unless ``force``), and an update that changes what must not change.
    """
    state = _read_state(out, False, state_file, made_by) if update else None
    if state is not None:
        return _prepare_update(
            out,
            state,
            want,
            state_file=state_file,
            study=study,
            evaluated_with=evaluated_with,
            may_change=may_change,
        )
    finished = os.path.exists(os.path.join(out, "results.json"))
    state = _read_state(out, force, state_file, made_by)
    if force and os.path.isdir(out) and os.listdir(out):
        _move_aside(out)
        state = None
    elif finished:
        raise UserInputError(
            f"{out} already holds a finished {study} (results.json); use force=True to run "
            "again (the earlier results are kept under previous/)."
        )
    elif state is not None and {k: state.get(k) for k in want} != want:
        recorded = ", ".join(
            f"{k} {state[k].get('name') if isinstance(state.get(k), dict) else state.get(k)}"
            for k in want
        )
        raise UserInputError(
            f"{out} holds an unfinished {study} with other settings ({recorded}); resume it "
            "with those settings or use force=True."
        )
    os.makedirs(out, exist_ok=True)
    if state is None:
        state = {
            **want,
            "version": __version__,
            "started": datetime.datetime.now().isoformat(timespec="seconds"),
            "elapsed_seconds": 0.0,
        }
        atomic_write(os.path.join(out, state_file), json.dumps(state, indent=2))
    else:
        log(f"resuming the unfinished {study} in {out}")
    return state


def _prepare_update(
    out: str,
    state: dict,
    want: dict,
    *,
    state_file: str,
    study: str,
    evaluated_with: tuple[str, ...],
    may_change: tuple[str, ...],
) -> dict:
    """``out``'s ``state``, moved to the settings ``want``, with the study's report
    (``results.json``, ``results.md``, ``figures/``) moved to ``out/previous/<timestamp>/``:
    the run then keeps every output still of these settings and redoes the rest. The update is
    recorded in the state's ``updates`` (when, the elapsed seconds before it, the preset's keys
    it changed, the ``source`` before it).

    **Raises** UserInputError where a kept output could be of other settings: a change of the
    preset's ``evaluated_with`` keys or of a key of ``want`` not in ``may_change``.
    """
    recorded = state["preset"]
    changed = [k for k in evaluated_with if recorded.get(k) != want["preset"].get(k)]
    changed += [
        k for k in want if k != "preset" and k not in may_change and state.get(k) != want[k]
    ]
    if changed:
        raise UserInputError(
            f"{out} holds a {study} of preset {recorded.get('name')!r}, seed "
            f"{state.get('seed')}; an update keeps its outputs, which were made with the "
            f"recorded {', '.join(changed)}, and those differ from this run's: run with the "
            "recorded settings, or with force=True to start afresh (the earlier contents are "
            "kept under previous/)."
        )
    report = [
        e for e in ("results.json", "results.md", "figures") if os.path.exists(os.path.join(out, e))
    ]
    if report:
        backup = os.path.join(out, "previous", stamp())
        os.makedirs(backup)
        for entry in report:
            shutil.move(os.path.join(out, entry), os.path.join(backup, entry))
        log(f"the earlier report of {out} moved to {backup}; updating the {study}")
    state.setdefault("updates", []).append(
        {
            "started": datetime.datetime.now().isoformat(timespec="seconds"),
            "elapsed_before": state.get("elapsed_seconds", 0.0),
            "preset_changed": sorted(
                k
                for k in set(recorded) | set(want["preset"])
                if recorded.get(k) != want["preset"].get(k)
            ),
            "source_before": state.get("source"),
        }
    )
    state.update(want)
    atomic_write(os.path.join(out, state_file), json.dumps(state, indent=2))
    return state


def _machine() -> str:
    return f"{platform.machine()}, {os.cpu_count()} cores, {platform.system()} {platform.release()}"


def _run_record(elapsed: float, updates: list | None = None) -> dict:
    """results.json's ``run``: wall time, machine, versions; with ``updates`` (a study's record of
    its updates, possibly empty) also each update with its own wall seconds."""
    import jax

    record = {
        "wall_seconds": elapsed,
        "machine": _machine(),
        "version": __version__,
        "jax": jax.__version__,
        "python": platform.python_version(),
        "finished": datetime.datetime.now().isoformat(timespec="seconds"),
    }
    if updates is not None:
        record["updates"] = _updates(updates, elapsed)
    return record


def _updates(updates: list, elapsed: float) -> list[dict]:
    """Each update with its own wall seconds: up to the next one's start, the last up to
    ``elapsed``."""
    out = []
    for i, u in enumerate(updates):
        end = updates[i + 1]["elapsed_before"] if i + 1 < len(updates) else elapsed
        out.append({**u, "wall_seconds": end - u["elapsed_before"]})
    return out


def update_note(run_record: dict, source: str | None = None) -> str:
    """The clause " in all; its last update (…) took N min" for results.md's run line, or nothing
    for a study never updated; ``source``: the study's source now, to say whether it changed."""
    ups = run_record.get("updates") or []
    if not ups:
        return ""
    last = ups[-1]
    what = (
        [f"preset's {', '.join(last['preset_changed'])} changed"] if last["preset_changed"] else []
    )
    if source is not None and last["source_before"] != source:
        what.append(f"source before: {last['source_before']}")
    why = f"; {'; '.join(what)}" if what else ""
    return (
        f" in all; its last update ({last['started'].replace('T', ' ')}{why}) took "
        f"{last['wall_seconds'] / 60:.1f} min"
    )


def check_force_update(force: bool, update: bool) -> None:
    """A study's ``force`` and ``update`` exclude each other."""
    if force and update:
        raise UserInputError(
            "force=True and update=True exclude each other: the first starts afresh, the "
            "second keeps what is still valid; give one."
        )


def _check_workers(workers) -> int:
    if workers is None:
        return default_workers()
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise UserInputError(f"workers must be a positive integer; got {workers!r}.")
    return workers
