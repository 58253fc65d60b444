"""Saving and loading trained policies (leaves + JSON metadata beside them).

A policy saved as ``PATH`` is two files: ``PATH.eqx`` (``eqx.tree_serialise_leaves`` of the
:class:`~distil_jax.policy.MLPPolicy`) and ``PATH.json`` (metadata). ``PATH`` may be given with
or without the ``.eqx`` suffix. The metadata holds the format version, the policy class, the
selected measurement names, the width, the column structure and input bounds, the training
configuration, the seed, a loss-history summary (and the full history), the package version and
the SHA-256 of the leaves file.

Loading rebuilds the architecture from the metadata and checks, before anything is returned: the
format version, the leaves file's size and hash (truncated or corrupt files), the column's
measurement names and input bounds against the metadata (mismatched architecture), and the
deserialisation itself. Any failure is a :class:`~distil_jax.errors.UserInputError` with one
clear line — never a half-built policy. Existing files are never overwritten without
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
from .policy import AbstractPolicy, MLPPolicy

__all__ = [
    "FORMAT_VERSION",
    "policy_paths",
    "save_policy",
    "save_training_result",
    "load_policy",
    "read_metadata",
]

FORMAT_VERSION = 1
_FORMAT_NAME = "distil_jax.policy"


def policy_paths(path: str | os.PathLike) -> tuple[str, str]:
    """``(leaves_file, metadata_file)`` for a policy saved as ``path``."""
    p = os.fspath(path)
    stem = p[:-4] if p.endswith(".eqx") else (p[:-5] if p.endswith(".json") else p)
    return stem + ".eqx", stem + ".json"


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


def save_policy(
    path: str | os.PathLike,
    policy: AbstractPolicy,
    *,
    column: Column | None = None,
    training_config: dict | None = None,
    seed: int | None = None,
    loss_history=None,
    loss_summary: dict | None = None,
    extra: dict | None = None,
    force: bool = False,
) -> tuple[str, str]:
    """Save ``policy`` (an :class:`MLPPolicy`) as ``path`` (.eqx + .json); returns both paths.

    ``column``: the column the policy was built for (default: the SPEC column); its structure is
    stored, and a column whose candidate measurements or input bounds do not fit the policy is
    refused (ValueError). Raises FileExistsError if either file exists and not ``force``.
    """
    if not isinstance(policy, MLPPolicy):
        raise TypeError(
            f"save_policy stores MLPPolicy modules; got {type(policy).__name__}. Serialise "
            "custom policies with eqx.tree_serialise_leaves directly."
        )
    leaves_path, meta_path = policy_paths(path)
    existing = [p for p in (leaves_path, meta_path) if os.path.exists(p)]
    if existing and not force:
        raise FileExistsError(
            f"refusing to overwrite the existing policy {existing[0]}; pass --force (force=True)."
        )
    default_column = column is None
    column = Column() if default_column else column
    names = column.measurement_names
    if (
        column.n_measurements != policy.n_candidates
        or not np.allclose(np.asarray(column.u_max), policy.u_max)
        or any(name not in names for name in policy.measurement_names)
    ):
        raise ValueError(
            f"the policy was built for {policy.n_candidates} candidate measurements and u_max = "
            f"{list(policy.u_max)}; the column "
            + ("(by default the SPEC column) " if default_column else "")
            + f"has {column.n_measurements} and {np.asarray(column.u_max).tolist()}: pass the "
            "policy's own column, save_policy(path, policy, column=col)."
        )
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, policy)
    payload = buf.getvalue()
    meta = {
        "format": _FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "policy_class": "MLPPolicy",
        "measurement_names": list(policy.measurement_names),
        "width": int(policy.width),
        "u_max": list(policy.u_max),
        "n_candidates": int(policy.n_candidates),
        "column": {"n_stages": column.n_stages, "feed_stage": column.feed_stage},
        "training_config": training_config,
        "seed": seed,
        "loss_summary": loss_summary,
        "loss_history": None if loss_history is None else np.asarray(loss_history, float),
        "package_version": __version__,
        "leaves_sha256": hashlib.sha256(payload).hexdigest(),
        "leaves_bytes": len(payload),
    }
    if extra:
        meta["extra"] = extra
    atomic_write(leaves_path, payload)
    atomic_write(meta_path, json.dumps(_jsonable(meta), indent=1).encode())
    return leaves_path, meta_path


def read_metadata(path: str | os.PathLike) -> dict:
    """The metadata of a saved policy, checked for format and version."""
    leaves_path, meta_path = policy_paths(path)
    if not os.path.exists(meta_path):
        if os.path.exists(leaves_path):
            raise UserInputError(
                f"policy metadata file {meta_path} is missing (the leaves file {leaves_path} "
                "alone cannot be loaded)."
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
    return meta


def load_policy(path: str | os.PathLike, column: Column | None = None) -> tuple[MLPPolicy, dict]:
    """Load a policy saved by :func:`save_policy`; returns ``(policy, metadata)``.

    ``column`` (default: a column of the saved structure with SPEC parameters) must provide the
    saved measurement names and the same input bounds. Raises UserInputError on any problem.
    """
    leaves_path, meta_path = policy_paths(path)
    meta = read_metadata(path)
    if not os.path.exists(leaves_path):
        raise UserInputError(f"policy leaves file {leaves_path} is missing.")
    try:
        names = [str(n) for n in meta["measurement_names"]]
        width = int(meta["width"])
        u_max = [float(v) for v in meta["u_max"]]
        n_cand = int(meta["n_candidates"])
        structure = meta["column"]
        if meta["policy_class"] != "MLPPolicy":
            raise ValueError(f"unknown policy class {meta['policy_class']!r}")
    except (KeyError, TypeError, ValueError) as err:
        raise UserInputError(f"policy metadata {meta_path} is incomplete: {err}") from None
    if column is None:
        try:
            column = Column(n_stages=structure["n_stages"], feed_stage=structure["feed_stage"])
        except (KeyError, TypeError, ValueError) as err:
            raise UserInputError(f"policy metadata {meta_path}: bad column: {err}") from None
    with open(leaves_path, "rb") as f:
        payload = f.read()
    if len(payload) != meta.get("leaves_bytes") or (
        hashlib.sha256(payload).hexdigest() != meta.get("leaves_sha256")
    ):
        raise UserInputError(
            f"policy file {leaves_path} is truncated or corrupt (size/hash differ from "
            f"{meta_path})."
        )
    if column.n_measurements != n_cand or not np.allclose(np.asarray(column.u_max), u_max):
        raise UserInputError(
            f"policy {leaves_path} was trained for {n_cand} candidate measurements and "
            f"u_max = {u_max}; the column has {column.n_measurements} and "
            f"{np.asarray(column.u_max).tolist()} (mismatched architecture)."
        )
    try:
        # The template's values are replaced by the saved leaves; a zero output bias builds it
        # for any column (the nominal bias needs u_max/2 < u_nominal < u_max).
        template = MLPPolicy(
            column, jax.random.PRNGKey(0), names=names, width=width, output_bias="zero"
        )
    except ValueError as err:
        raise UserInputError(f"policy {leaves_path} does not fit this column: {err}") from None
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
    column: Column | None = None,
    extra: dict | None = None,
    force: bool = False,
) -> tuple[str, str]:
    """Save a :class:`~distil_jax.training.TrainingResult`'s policy with its configuration,
    seed, loss history and summary, and κ_reg's selected measurements (``extra`` adds to it)."""
    return save_policy(
        path,
        result.policy,
        column=column,
        training_config=result.config.to_json(),
        seed=result.seed,
        loss_history=result.history["loss"],
        loss_summary=result.summary(),
        extra={"selected_measurements": list(result.selected_names), **(extra or {})},
        force=force,
    )
