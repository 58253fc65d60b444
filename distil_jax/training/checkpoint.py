"""Training checkpoints: one file, a JSON header and the serialised state, written atomically.

The file is ``CHECKPOINT_MAGIC``, the header's length (8 bytes, little-endian), the header
(config, seed, phase, iterations done, kept measurements, history) and the leaves
(``eqx.tree_serialise_leaves``) of ``(state, penalised parameters or None)``. Header format 2
holds the optax state of :func:`~distil_jax.training.make_optimizer`; format 1 files (whose
optimiser state had no step guard or schedule in it) are converted on reading. Format 3 is
format 2 with the header's ``"sha256"``: the SHA-256 of the rest of the header (canonical JSON,
sorted keys) and the leaves, checked on reading; files of formats 1 and 2 have none.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import itertools
import json
import os

import equinox as eqx
import jax.numpy as jnp
import optax

from .._io import atomic_write
from .._version import __version__
from ..errors import UserInputError
from ..plant import AbstractPlant
from ..policy import AbstractPolicy
from .config import TrainingConfig
from .polish import polish_optimizer
from .selection import restrict
from .step import TrainState, make_optimizer

__all__ = ["CHECKPOINT_MAGIC", "Saved", "checkpoint_progress", "load", "save"]

CHECKPOINT_MAGIC = b"DISTIL-JAX-CHECKPOINT v1\n"
FORMAT = 3
_CHECKSUM = "sha256"  # the header's field: the digest of the rest of the header and the payload
_FIRST_CHECKSUMMED_FORMAT = 3


def _digest(header: dict, payload: bytes) -> str:
    """SHA-256 (hex) of ``header`` without its checksum, as canonical JSON, and ``payload``."""
    rest = {k: v for k, v in header.items() if k != _CHECKSUM}
    canonical = json.dumps(rest, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(canonical + payload).hexdigest()


def _write(path: str, header: dict, tree) -> None:
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, tree)
    payload = buf.getvalue()
    head = json.dumps({**header, _CHECKSUM: _digest(header, payload)}).encode()
    atomic_write(path, CHECKPOINT_MAGIC + len(head).to_bytes(8, "little") + head + payload)


def _check_integrity(path: str, header: dict, payload: bytes) -> None:
    """Refuse a checkpoint whose checksum is missing (from format 3 on) or does not match."""
    saved = header.get(_CHECKSUM)
    fmt = header.get("format", 1)
    needs_checksum = not isinstance(fmt, int) or fmt >= _FIRST_CHECKSUMMED_FORMAT
    if saved is None and not needs_checksum:
        return  # written before checkpoints carried a checksum
    if saved != _digest(header, payload):
        raise UserInputError(
            f"checkpoint {path} was changed or corrupted after it was written (its SHA-256 "
            "does not match): delete it and train afresh, or restore it from a copy."
        )


def read(path: str) -> tuple[dict, bytes]:
    """``(header, payload)`` of the checkpoint at ``path``, its checksum verified and removed
    from ``header``.

    **Raises** UserInputError if it is not a checkpoint, is corrupt, or was changed since it was
    written (its SHA-256 missing or not matching; files of formats 1 and 2 have none).
    """
    with open(path, "rb") as f:
        raw = f.read()
    if not raw.startswith(CHECKPOINT_MAGIC):
        raise UserInputError(f"{path} is not a distil_jax training checkpoint.")
    off = len(CHECKPOINT_MAGIC)
    try:
        n = int.from_bytes(raw[off : off + 8], "little")
        header = json.loads(raw[off + 8 : off + 8 + n])
    except (ValueError, UnicodeDecodeError) as err:
        raise UserInputError(f"checkpoint {path} is corrupt (bad header): {err}") from None
    if not isinstance(header, dict):
        raise UserInputError(f"checkpoint {path} is corrupt (bad header): not a JSON object")
    payload = raw[off + 8 + n :]
    _check_integrity(path, header, payload)
    header.pop(_CHECKSUM, None)
    return header, payload


def checkpoint_progress(path: str | os.PathLike) -> tuple[int, int]:
    """``(iterations done, iterations in all)`` of the run a checkpoint was written by."""
    path = os.fspath(path)
    header, _ = read(path)
    try:
        config = TrainingConfig.from_json(header["config"])
        phase, done = int(header["phase"]), int(header["iteration"])
    except (KeyError, TypeError, ValueError) as err:
        raise UserInputError(f"checkpoint {path} is corrupt (bad header): {err}") from None
    lengths = config.phase_lengths
    return sum(lengths[:phase]) + done, sum(lengths)


def save(
    path: str,
    config: TrainingConfig,
    seed: int,
    where: tuple[int, int],
    history: dict,
    state: TrainState,
    penalised: AbstractPolicy | None = None,
    keep: list[int] | None = None,
) -> None:
    """Write the checkpoint of a run of ``config`` and ``seed`` at ``where`` = (phase,
    iterations done in it): its ``history``, ``state`` and κ_reg's ``penalised`` policy and
    ``keep`` (the selected inputs) once the retrain has begun."""
    header = {
        "format": FORMAT,
        "package_version": __version__,
        "config": config.to_json(),
        "seed": seed,
        "phase": where[0],
        "iteration": where[1],
        "keep": keep,
        "history": history,
    }
    pen = None if penalised is None else eqx.filter(penalised, eqx.is_inexact_array)
    _write(path, header, (state, pen))


@dataclasses.dataclass
class Saved:
    """A checkpoint read back: ``phase`` and ``iteration`` (done in it), the ``history`` so
    far, the phase's ``state``, and κ_reg's ``penalised`` policy once in the retrain."""

    phase: int
    iteration: int
    history: dict
    state: TrainState
    penalised: AbstractPolicy | None


def _saved_config(header: dict) -> dict | None:
    """The checkpoint's config as this version writes it (fields added since get defaults)."""
    try:
        return TrainingConfig.from_json(header["config"]).to_json()
    except (KeyError, TypeError, ValueError):
        return header.get("config")


def _check_same_run(path: str, header: dict, config: TrainingConfig, seed: int) -> None:
    saved_config = _saved_config(header)
    if saved_config == config.to_json() and header.get("seed") == seed:
        return
    saved = dict(saved_config or {}, seed=header.get("seed"))
    now = dict(config.to_json(), seed=seed)
    diff = [
        f"{k}: {saved.get(k)!r} there, {now.get(k)!r} now"
        for k in sorted(set(saved) | set(now))
        if saved.get(k) != now.get(k)
    ]
    raise UserInputError(
        f"checkpoint {path} was written by a different configuration or seed "
        f"({'; '.join(diff[:4])}{'; ...' if len(diff) > 4 else ''}): resume with the "
        "same settings, or start afresh (the checkpoint is then overwritten)."
    )


def _deserialise(payload: bytes, template, path: str):
    try:
        return eqx.tree_deserialise_leaves(io.BytesIO(payload), template)
    except Exception as err:
        raise UserInputError(f"checkpoint {path} is corrupt or does not match: {err}") from None


def load(
    path: str, config: TrainingConfig, seed: int, plant: AbstractPlant, init: AbstractPolicy
) -> Saved:
    """Read the checkpoint of a run of ``config`` and ``seed`` from ``init``.

    **Raises** FileNotFoundError without a file; UserInputError if it is not a checkpoint, is
    corrupt, or was written by another configuration or seed.
    """
    if not os.path.exists(path):
        raise FileNotFoundError(f"no checkpoint to resume from at {path}.")
    header, payload = read(path)
    _check_same_run(path, header, config, seed)
    phase, done, history = header["phase"], header["iteration"], header["history"]
    # The state's shape: the phase's policy (κ_reg's retrain and polish: on the kept inputs)
    # and optimiser (the polish's: L-BFGS).
    restricted = phase >= 1 and config.n_phases == 2
    policy = restrict(init, init, plant, header["keep"]) if restricted else init
    optim = polish_optimizer() if phase == config.polish_phase else make_optimizer(config, phase)
    pen_template = eqx.filter(init, eqx.is_inexact_array) if restricted else None
    if header.get("format", 1) == 1:
        pairs = zip(history["skipped"], history["phase"], strict=True)
        phase_skips = [bool(s) for s, p in pairs if p == phase]
        state, pen = _read_format_1(payload, path, policy, optim, pen_template, phase_skips)
    else:
        template = (TrainState.initial(policy, optim), pen_template)
        state, pen = _deserialise(payload, template, path)
    penalised = None if pen is None else eqx.combine(pen, init)
    return Saved(phase, done, history, state, penalised)


# The optimiser of format-1 checkpoints: RMSProp with its step size as state, and the counters
# beside it; a skipped step left all of it untouched.
_FORMAT_1_OPTIM = optax.inject_hyperparams(optax.rmsprop)(
    learning_rate=1e-3, decay=0.9, eps=1e-8, eps_in_sqrt=False
)


def _read_format_1(payload, path, policy, optim, pen_template, skipped: list[bool]):
    """A format-1 payload as this version's state: its parameters and RMSProp statistics, the
    iteration count and ``apply_if_finite``'s counters rebuilt from the phase's ``skipped``."""
    params = eqx.filter(policy, eqx.is_inexact_array)
    zero = jnp.zeros((), jnp.int64)
    template = ((params, _FORMAT_1_OPTIM.init(params), zero, zero), pen_template)
    (params, old, _, n_failed), pen = _deserialise(payload, template, path)
    trailing = sum(1 for _ in itertools.takewhile(bool, reversed(skipped)))
    new = TrainState.initial(eqx.combine(params, policy), optim)
    count = jnp.asarray(len(skipped), jnp.int32)  # iterations done: the schedule's count too
    guard = new.opt_state.inner_state._replace(
        notfinite_count=jnp.asarray(trailing, jnp.int32),
        last_finite=jnp.asarray(not (skipped and skipped[-1])),
        total_notfinite=jnp.asarray(sum(skipped), jnp.int32),
        inner_state=old.inner_state,  # RMSProp's statistics
    )
    schedules = new.opt_state.hyperparams_states
    opt_state = new.opt_state._replace(
        count=count,
        hyperparams_states={k: s._replace(count=count) for k, s in schedules.items()},
        inner_state=guard,
    )
    return dataclasses.replace(new, opt_state=opt_state, n_failed_trajectories=n_failed), pen
