"""Saving and loading trained policies (leaves + JSON metadata beside them).

A policy saved as ``PATH`` is two files: ``PATH.eqx`` (``eqx.tree_serialise_leaves`` of the
:class:`~distil_jax.policy.MLPPolicy`, :class:`~distil_jax.policy.StatefulMLPPolicy` or
:class:`~distil_jax.OffsetFreePolicy`) and ``PATH.json`` (metadata). ``PATH`` may be given with or
without the ``.eqx`` suffix. The metadata holds the format version, the policy class, the selected
measurement names, the width (and ``n_memory`` for a stateful policy, ``integral`` — reference,
``c_max``, ``anti_windup`` — for an offset-free one), the output box (``output_bounds``;
``u_max`` is its upper end), the number and names of the candidate measurements, the plant, the
training configuration, the seed, a loss-history summary (and the full history), the package
version, the SHA-256 of the leaves file and ``metadata_sha256``, the SHA-256 of the metadata
itself (every other field, as canonical JSON: sorted keys, no spaces).

A save is one unit: the leaves file is written first and the metadata last, as the commit marker
that names the leaves' hash (an overwrite with ``force=True`` removes the old metadata first). A
crash can therefore leave only a whole policy, or the leaves without metadata — an *unfinished*
save (:func:`policy_status`), which is never loaded and which the next save replaces.

The plant: for a :class:`~distil_jax.Column` its structure (``column``: ``n_stages``,
``feed_stage``), from which :func:`load_policy` rebuilds a column with the paper's parameters;
for any other plant its class name and input names (``plant``), and ``column`` is null — such a
policy is loaded by passing the plant (``load_policy(path, plant)``). Files written before the
output box, the candidate names and ``n_memory`` were stored (the paper's policies) load as
before: their box is the paper's (½u_max, u_max).

Loading rebuilds the architecture from the metadata and checks, before anything is returned: the
format version, the metadata's checksum (files written before it was stored, such as the paper's
policies, have none and load as before), the leaves file's size and hash, the plant's
measurements and the policy's output box against the metadata (mismatched architecture), and the
deserialisation itself. Any failure is a :class:`~distil_jax.errors.UserInputError` with one
clear line — never a half-built policy. A saved policy is never overwritten without
``force=True``. Both files are written to temporary files and renamed into place.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from typing import Any

import equinox as eqx
import jax
import numpy as np

from . import _numerics  # noqa: F401  (float64)
from ._io import atomic_write
from ._version import __version__
from .column import Column
from .errors import UserInputError
from .measurements import select_measurements
from .offset_free import OffsetFreePolicy
from .plant import AbstractPlant
from .policy import AbstractPolicy, MLPPolicy, StatefulMLPPolicy

__all__ = [
    "FORMAT_VERSION",
    "policy_paths",
    "policy_status",
    "save_policy",
    "save_training_result",
    "load_policy",
    "read_metadata",
]

FORMAT_VERSION = 1
_FORMAT_NAME = "distil_jax.policy"
#: The policy classes a file can hold, by the name stored as ``policy_class``.
_CLASSES = {
    "MLPPolicy": MLPPolicy,
    "StatefulMLPPolicy": StatefulMLPPolicy,
    "OffsetFreePolicy": OffsetFreePolicy,
}


def policy_paths(path: str | os.PathLike) -> tuple[str, str]:
    """``(leaves_file, metadata_file)`` for a policy saved as ``path``."""
    p = os.fspath(path)
    stem = p[:-4] if p.endswith(".eqx") else (p[:-5] if p.endswith(".json") else p)
    return stem + ".eqx", stem + ".json"


def _checked_target(path: str | os.PathLike) -> tuple[str, str]:
    """:func:`policy_paths` of a path that names a policy (not a directory); UserInputError."""
    p = os.fspath(path)
    leaves_path, meta_path = policy_paths(p)
    stem = os.path.basename(leaves_path[: -len(".eqx")])
    if stem in ("", ".", "..") or p.endswith(("/", os.sep)):
        raise UserInputError(
            f"a policy path must name a file (PATH, saved as PATH.eqx and PATH.json); got "
            f"{p!r}, which names a directory: give e.g. {os.path.join(p, 'policy')!r}."
        )
    for q in (p, leaves_path, meta_path):
        if os.path.isdir(q):
            raise UserInputError(
                f"a policy path must name a file; {q} is a directory: give e.g. "
                f"{os.path.join(q, 'policy')!r}."
            )
    return leaves_path, meta_path


def _metadata_digest(meta: dict) -> str:
    """SHA-256 of the metadata without ``metadata_sha256``, as canonical JSON (sorted keys, no
    spaces): the same for the dictionary saved and the one read back."""
    body = {k: v for k, v in meta.items() if k != "metadata_sha256"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray | jax.Array):
        return _jsonable(np.asarray(x).tolist())
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def _one_plant(plant: AbstractPlant | None, column: Column | None) -> AbstractPlant | None:
    # ``column=`` is the older name of ``plant=``; both may not be given.
    if plant is not None and column is not None and plant is not column:
        raise ValueError("give the plant once: plant= or column=, not both.")
    plant = column if plant is None else plant
    if plant is not None and not isinstance(plant, AbstractPlant):
        raise TypeError(f"plant must be an AbstractPlant; got {type(plant).__name__}.")
    return plant


def _fits(plant: AbstractPlant, n_candidates: int, names, low, high) -> bool:
    """Whether ``plant`` has the policy's candidate count, its measurement names and its box."""
    p_low, p_high = (np.asarray(b, dtype=float) for b in plant.policy_output_bounds())
    return (
        plant.n_measurements == n_candidates
        and all(name in plant.measurement_names for name in names)
        and p_low.shape == np.shape(low)
        and np.allclose(p_low, low)
        and np.allclose(p_high, high)
    )


def _plant_words(plant: AbstractPlant) -> str:
    return "column" if isinstance(plant, Column) else f"plant ({type(plant).__name__})"


def _policy_class(policy: AbstractPolicy) -> str:
    """The name stored as ``policy_class``; TypeError for a class a file cannot hold."""
    policy_class = next((k for k, v in _CLASSES.items() if type(policy) is v), None)
    if policy_class is None:
        raise TypeError(
            f"save_policy stores MLPPolicy, StatefulMLPPolicy and OffsetFreePolicy modules; got "
            f"{type(policy).__name__}. Serialise custom policies with "
            "eqx.tree_serialise_leaves directly."
        )
    return policy_class


def _policy_plant(
    policy: AbstractPolicy, plant: AbstractPlant | None, column: Column | None
) -> AbstractPlant:
    """The plant to store (default: the paper's column), checked to fit the policy."""
    plant = _one_plant(plant, column)
    default_plant = plant is None
    plant = Column() if default_plant else plant
    low, high = np.asarray(policy.u_low, float), np.asarray(policy.u_high, float)
    if not _fits(plant, policy.n_candidates, policy.measurement_names, low, high) or (
        select_measurements(plant, policy.measurement_names).indices != policy.selection.indices
    ):
        p_low, p_high = (np.asarray(b).tolist() for b in plant.policy_output_bounds())
        raise ValueError(
            f"the policy was built for {policy.n_candidates} candidate measurements and the "
            f"output box ({low.tolist()}, {high.tolist()}); the {_plant_words(plant)} "
            + ("(by default the paper's column) " if default_plant else "")
            + f"has {plant.n_measurements} and ({p_low}, {p_high}): pass the policy's own "
            "plant, save_policy(path, policy, plant=...)."
        )
    return plant


def _metadata(
    policy: AbstractPolicy,
    plant: AbstractPlant,
    payload: bytes,
    *,
    training_config: dict | None,
    seed: int | None,
    loss_history,
    loss_summary: dict | None,
    extra: dict | None,
) -> dict:
    """The metadata of ``policy`` saved for ``plant`` with the leaves ``payload`` (module doc);
    the keyword arguments are stored as given (:func:`save_policy`)."""
    is_column = isinstance(plant, Column)
    meta = {
        "format": _FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "policy_class": _policy_class(policy),
        "measurement_names": list(policy.measurement_names),
        "width": int(policy.width),
        "u_max": list(policy.u_high),
        "output_bounds": {"low": list(policy.u_low), "high": list(policy.u_high)},
        "n_candidates": int(policy.n_candidates),
        "candidate_names": list(plant.measurement_names),
        "column": (
            {"n_stages": plant.n_stages, "feed_stage": plant.feed_stage} if is_column else None
        ),
        "plant": {"class": type(plant).__name__, "input_names": list(plant.input_names)},
        "training_config": training_config,
        "seed": seed,
        "loss_summary": loss_summary,
        "loss_history": None if loss_history is None else np.asarray(loss_history, float),
        "package_version": __version__,
        "leaves_sha256": hashlib.sha256(payload).hexdigest(),
        "leaves_bytes": len(payload),
    }
    if isinstance(policy, StatefulMLPPolicy):
        meta["n_memory"] = int(policy.n_memory)
    if isinstance(policy, OffsetFreePolicy):  # the static fields its constructor takes
        meta["integral"] = {
            "reference": list(policy.reference),
            "c_max": policy.c_max,
            "anti_windup": policy.anti_windup,
        }
    if extra:
        meta["extra"] = extra
    return meta


def save_policy(
    path: str | os.PathLike,
    policy: AbstractPolicy,
    *,
    plant: AbstractPlant | None = None,
    column: Column | None = None,
    training_config: dict | None = None,
    seed: int | None = None,
    loss_history=None,
    loss_summary: dict | None = None,
    extra: dict | None = None,
    force: bool = False,
) -> tuple[str, str]:
    """Save ``policy`` as ``path`` (.eqx + .json; module doc); returns both paths.

    **Arguments:** ``policy``: an :class:`MLPPolicy` or a :class:`StatefulMLPPolicy`.
    ``plant`` (or its older name ``column``): the plant the policy was built for (default: the
    paper's column); a column's structure is stored, another plant's class and input names.
    ``training_config``, ``seed``, ``loss_history``, ``loss_summary``, ``extra``: stored in the
    metadata as given. ``force``: overwrite existing files.

    The leaves are written first and the metadata last (module doc); an unfinished save at
    ``path`` (the leaves without metadata) is replaced without ``force``.

    **Raises** TypeError for another policy class; UserInputError if ``path`` names a directory
    (e.g. ends in a separator); ValueError if the plant's candidate measurements or the policy's
    output box do not fit the policy; FileExistsError if a saved policy (its metadata file) is
    there and not ``force``.
    """
    _policy_class(policy)
    leaves_path, meta_path = _checked_target(path)
    if os.path.exists(meta_path) and not force:
        raise FileExistsError(
            f"refusing to overwrite the existing policy {meta_path}; pass force=True."
        )
    plant = _policy_plant(policy, plant, column)
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, policy)
    payload = buf.getvalue()
    meta = _metadata(
        policy,
        plant,
        payload,
        training_config=training_config,
        seed=seed,
        loss_history=loss_history,
        loss_summary=loss_summary,
        extra=extra,
    )
    meta = _jsonable(meta)
    meta["metadata_sha256"] = _metadata_digest(meta)
    if os.path.exists(meta_path):
        os.unlink(meta_path)  # force=True: the old policy is now an unfinished save, never mixed
    atomic_write(leaves_path, payload)
    atomic_write(meta_path, json.dumps(meta, indent=1).encode())  # last: the commit marker
    return leaves_path, meta_path


def read_metadata(path: str | os.PathLike) -> dict:
    """The metadata of a saved policy, checked for format, version and checksum.

    **Raises** UserInputError for an unfinished save, a missing, unreadable or changed file.
    """
    leaves_path, meta_path = policy_paths(path)
    if not os.path.exists(meta_path):
        if os.path.exists(leaves_path):
            raise UserInputError(
                f"policy {os.fspath(path)} is an unfinished save ({leaves_path} without its "
                f"metadata {meta_path}): save the policy again, which replaces it, or delete "
                f"{leaves_path}."
            )
        raise UserInputError(f"no saved policy at {os.fspath(path)} (expected {leaves_path}).")
    try:
        with open(meta_path, encoding="utf-8") as f:
            meta = json.load(f)
    except (OSError, ValueError) as err:
        raise UserInputError(f"policy metadata {meta_path} is corrupt: {err}") from None
    if not isinstance(meta, dict) or meta.get("format") != _FORMAT_NAME:
        raise UserInputError(f"{meta_path} is not distil_jax policy metadata.")
    if meta.get("format_version") != FORMAT_VERSION:
        raise UserInputError(
            f"policy {meta_path} has format version {meta.get('format_version')!r}; this "
            f"distil_jax ({__version__}) reads version {FORMAT_VERSION}."
        )
    # Files written before the checksum was stored (the paper's policies) have none.
    if "metadata_sha256" in meta and meta["metadata_sha256"] != _metadata_digest(meta):
        raise UserInputError(
            f"policy metadata {meta_path} was changed or corrupted after it was saved (its "
            "checksum differs): restore the file or save the policy again."
        )
    return meta


def _read_leaves(leaves_path: str, meta_path: str, meta: dict) -> bytes:
    """The leaves file's bytes, checked against the size and hash its metadata names."""
    if not os.path.exists(leaves_path):
        raise UserInputError(f"policy leaves file {leaves_path} is missing.")
    try:
        with open(leaves_path, "rb") as f:
            payload = f.read()
    except OSError as err:
        raise UserInputError(f"policy leaves file {leaves_path}: {err.strerror}.") from None
    if len(payload) != meta.get("leaves_bytes") or (
        hashlib.sha256(payload).hexdigest() != meta.get("leaves_sha256")
    ):
        raise UserInputError(
            f"policy file {leaves_path} is truncated or corrupt (size/hash differ from "
            f"{meta_path}): restore it or save the policy again."
        )
    return payload


def policy_status(path: str | os.PathLike) -> str:
    """What is saved at ``path``: ``"absent"`` (neither file), ``"unfinished"`` (the leaves
    without metadata: an interrupted save, never loaded, replaced by the next save), ``"saved"``
    (both files, the metadata's checksum and the leaves' hash verified) or ``"damaged"``
    (anything else; :func:`load_policy` says what is wrong)."""
    leaves_path, meta_path = policy_paths(path)
    if not os.path.exists(meta_path):
        return "unfinished" if os.path.exists(leaves_path) else "absent"
    try:
        _read_leaves(leaves_path, meta_path, read_metadata(path))
    except UserInputError:
        return "damaged"
    return "saved"


def _architecture(meta: dict) -> dict:
    """The policy's class and constructor arguments, and its output box, from the metadata
    (files without ``output_bounds`` have the paper's box (½u_max, u_max))."""
    cls = _CLASSES.get(meta["policy_class"])
    if cls is None:
        raise ValueError(f"unknown policy class {meta['policy_class']!r}")
    arch = {
        "cls": cls,
        "names": [str(n) for n in meta["measurement_names"]],
        "width": int(meta["width"]),
        "n_candidates": int(meta["n_candidates"]),
    }
    if cls is StatefulMLPPolicy:
        arch["n_memory"] = int(meta["n_memory"])
    if cls is OffsetFreePolicy:
        integral = meta["integral"]
        arch["integral"] = {
            "reference": [float(v) for v in integral["reference"]],
            "c_max": float(integral["c_max"]),
            "anti_windup": float(integral["anti_windup"]),
        }
    bounds = meta.get("output_bounds")
    if bounds is None:
        high = np.asarray([float(v) for v in meta["u_max"]])
        arch["low"], arch["high"] = 0.5 * high, high
    else:
        arch["low"] = np.asarray([float(v) for v in bounds["low"]])
        arch["high"] = np.asarray([float(v) for v in bounds["high"]])
    return arch


def _saved_plant(meta: dict, meta_path: str) -> AbstractPlant:
    """The plant rebuilt from the metadata: a column of the saved structure."""
    structure = meta.get("column")
    if structure is None:
        kind = (meta.get("plant") or {}).get("class", "another plant")
        raise UserInputError(
            f"policy {meta_path} was saved for a {kind} plant, which cannot be rebuilt from the "
            "file: pass the plant, load_policy(path, plant)."
        )
    try:
        return Column(n_stages=structure["n_stages"], feed_stage=structure["feed_stage"])
    except (KeyError, TypeError, ValueError) as err:
        raise UserInputError(f"policy metadata {meta_path}: bad column: {err}") from None


def load_policy(
    path: str | os.PathLike,
    plant: AbstractPlant | None = None,
    *,
    column: Column | None = None,
) -> tuple[AbstractPolicy, dict]:
    """Load a policy saved by :func:`save_policy`; returns ``(policy, metadata)``.

    ``plant`` (or its older name ``column``; default: a column of the saved structure with the
    paper's parameters, which a policy saved for another plant needs instead) must provide the
    saved candidate measurements and the policy's output box. The policy is an
    :class:`MLPPolicy` or a :class:`StatefulMLPPolicy`, as saved.

    **Raises** UserInputError on any problem with the files or the plant.
    """
    leaves_path, meta_path = policy_paths(path)
    meta = read_metadata(path)
    payload = _read_leaves(leaves_path, meta_path, meta)
    try:
        arch = _architecture(meta)
    except (KeyError, TypeError, ValueError) as err:
        raise UserInputError(f"policy metadata {meta_path} is incomplete: {err}") from None
    plant = _one_plant(plant, column)
    if plant is None:
        plant = _saved_plant(meta, meta_path)
    n_cand, low, high = arch["n_candidates"], arch["low"], arch["high"]
    candidates = meta.get("candidate_names")
    p_low, p_high = (np.asarray(b, dtype=float) for b in plant.policy_output_bounds())
    if (
        plant.n_measurements != n_cand
        or (candidates is not None and list(plant.measurement_names) != list(candidates))
        or p_low.shape != low.shape
        or not (np.allclose(p_low, low) and np.allclose(p_high, high))
    ):
        raise UserInputError(
            f"policy {leaves_path} was trained for {n_cand} candidate measurements and the "
            f"output box ({low.tolist()}, {high.tolist()}); the {_plant_words(plant)} has "
            f"{plant.n_measurements} and ({p_low.tolist()}, {p_high.tolist()}) (mismatched "
            "architecture)."
        )
    kwargs = {"names": arch["names"], "width": arch["width"], "output_bias": "zero"}
    if "n_memory" in arch:
        kwargs["n_memory"] = arch["n_memory"]
    kwargs.update(arch.get("integral", {}))
    try:
        # The template's values are replaced by the saved leaves; a zero output bias builds it
        # for any plant (the nominal bias needs u_nominal strictly inside the output box).
        template = arch["cls"](plant, jax.random.PRNGKey(0), **kwargs)
    except ValueError as err:
        raise UserInputError(
            f"policy {leaves_path} does not fit this {_plant_words(plant)}: {err}"
        ) from None
    try:
        policy = eqx.tree_deserialise_leaves(io.BytesIO(payload), template)
    except Exception as err:  # shape/dtype mismatch or unreadable payload
        raise UserInputError(
            f"policy {leaves_path} does not match its metadata (mismatched architecture or "
            f"corrupt file): {err}"
        ) from None
    leaves = jax.tree_util.tree_leaves(eqx.filter(policy, eqx.is_inexact_array))
    if not all(np.all(np.isfinite(np.asarray(x))) for x in leaves):
        raise UserInputError(f"policy {leaves_path} contains non-finite parameters.")
    return policy, meta


def save_training_result(
    path: str | os.PathLike,
    result,
    *,
    plant: AbstractPlant | None = None,
    column: Column | None = None,
    extra: dict | None = None,
    force: bool = False,
) -> tuple[str, str]:
    """Save a :class:`~distil_jax.training.TrainingResult`'s policy with its configuration,
    seed, loss history and summary, and κ_reg's selected measurements (``extra`` adds to it)."""
    return save_policy(
        path,
        result.policy,
        plant=plant,
        column=column,
        training_config=result.config.to_json(),
        seed=result.seed,
        loss_history=result.history["loss"],
        loss_summary=result.summary(),
        extra={"selected_measurements": list(result.selected_names), **(extra or {})},
        force=force,
    )
