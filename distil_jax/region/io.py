"""The operating region's file: ONE ``.npz`` (arrays and a ``metadata`` JSON string) that
training loads (docs/cli.md, File formats)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from .._io import atomic_write
from ..disturbances import DisturbanceSequence
from ..errors import UserInputError
from ..plant import AbstractPlant
from .coordinates import region_coordinates
from .operating_region import POINT_KEYS, OperatingRegion, RegionFit, RegionTrajectory

__all__ = ["REGION_FORMAT_VERSION", "load_region", "save_region"]

REGION_FORMAT_VERSION = 1

_ARRAYS = {
    # key in the file: expected ndim
    "initial_states": 2,
    "noise": 2,
    "T_mean": 1,
    "T_cov": 2,
    "M_mean": 1,
    "M_cov": 2,
    "T_points": 2,
    "M_points": 2,
    "T_target_corr": 2,
    "M_target_corr": 2,
    "trajectory_t": 1,
    "trajectory_z": 2,
    "trajectory_u": 2,
    "trajectory_d": 2,
    "trajectory_kept": 1,
    "solve_seconds": 1,
    "solve_iterations": 1,
    "solve_success": 1,
    "sequence_times": 1,
    "sequence_values": 2,
}


def _to_arrays(region: OperatingRegion) -> dict[str, np.ndarray]:
    f, tr = region.fit, region.trajectory
    return {
        "initial_states": region.initial_states,
        "noise": region.noise,
        "T_mean": f.T_mean,
        "T_cov": f.T_cov,
        "M_mean": f.M_mean,
        "M_cov": f.M_cov,
        "T_points": region.T_points,
        "M_points": region.M_points,
        "T_target_corr": region.T_target_corr,
        "M_target_corr": region.M_target_corr,
        "trajectory_t": tr.t,
        "trajectory_z": tr.z,
        "trajectory_u": tr.u,
        "trajectory_d": tr.d,
        "trajectory_kept": tr.kept,
        "solve_seconds": tr.solve_seconds,
        "solve_iterations": tr.solve_iterations,
        "solve_success": tr.solve_success,
        "sequence_times": np.asarray(region.sequence.times),
        "sequence_values": np.asarray(region.sequence.values),
    }


def save_region(path, region: OperatingRegion, *, force: bool = False) -> Path:
    """Save the :class:`~distil_jax.region.OperatingRegion` ``region`` to ONE ``.npz`` file.

    Keys: ``initial_states`` (N, n_z), ``noise`` (N, m), ``T_mean``/``T_cov``/``M_mean``/
    ``M_cov`` (the fit), ``T_points``/``M_points``, ``T_target_corr``/``M_target_corr``,
    ``trajectory_{t,z,u,d,kept}``, ``solve_{seconds,iterations,success}``,
    ``sequence_{times,values}`` and ``metadata`` (JSON: seeds, settings, truncation, the plant,
    the NMPC's summary, ``format_version``). Written atomically (temporary file, then rename).

    **Returns** the path. **Raises** FileExistsError if the file exists, unless ``force=True``.
    """
    path = Path(path)
    if path.exists() and not force:
        raise FileExistsError(f"{path} exists; pass force=True to overwrite it.")
    meta = dict(region.metadata)
    meta.setdefault("format_version", REGION_FORMAT_VERSION)
    meta["truncation"] = float(region.fit.truncation)
    buf = io.BytesIO()
    np.savez(buf, metadata=np.array(json.dumps(meta)), **_to_arrays(region))
    atomic_write(path, buf.getvalue())
    return path


def load_region(path, plant: AbstractPlant | None = None) -> OperatingRegion:
    """Load and validate a region saved by :func:`save_region`.

    **Arguments:** ``plant``, optional: the plant the region must be for (the column: its
    number of stages).

    **Returns** the :class:`~distil_jax.region.OperatingRegion`.

    **Raises** FileNotFoundError, or :class:`~distil_jax.errors.UserInputError` naming the file
    and the problem: not a region file, a missing key, an unknown format version, inconsistent
    shapes, non-finite points, or a region for another plant.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"region file {path} does not exist.")

    def bad(msg: str):
        raise UserInputError(f"{path}: {msg}")

    data, meta = _read(path, bad)
    _check_arrays(data, meta, bad)
    if plant is not None:
        why = region_coordinates(plant).mismatch(
            data["T_mean"].shape[0], data["initial_states"].shape[1]
        )
        if why is not None:
            bad(why)
    return _from_arrays(data, meta, bad)


def _read(path: Path, bad) -> tuple[dict[str, np.ndarray], dict]:
    """The file's arrays and its metadata, with every key present and a known format."""
    try:
        with np.load(path, allow_pickle=False) as npz:
            data = {k: npz[k] for k in npz.files}
    except (OSError, ValueError) as err:
        bad(f"not a region file (.npz written by save_region): {err}")
    missing = [k for k in ("metadata", *_ARRAYS) if k not in data]
    if missing:
        bad(f"not a region file: missing {', '.join(missing)}.")
    try:
        meta = json.loads(str(data["metadata"]))
    except json.JSONDecodeError as err:
        bad(f"metadata is not valid JSON: {err}")
    version = meta.get("format_version")
    if version != REGION_FORMAT_VERSION:
        bad(f"format_version {version!r} is not supported (expected {REGION_FORMAT_VERSION}).")
    for key, ndim in _ARRAYS.items():
        if data[key].ndim != ndim:
            bad(f"{key} must be {ndim}-D; got shape {data[key].shape}.")
    return data, meta


def _sizes(data, meta, bad) -> dict[str, int]:
    """The sizes of the plant the file is for: the column's from the fit's stage count n
    (n_z = 2n, m = n + 5, 2 inputs, 3 disturbances, two groups of n), another plant's from the
    names in ``metadata["plant"]`` (the groups as fitted)."""
    X = data["initial_states"]
    if "column" not in meta and "plant" in meta:
        try:
            names = {k: len(meta["plant"][f"{k}_names"]) for k in _NAMES}
        except (KeyError, TypeError):
            bad(f"metadata 'plant' must list {', '.join(f'{k}_names' for k in _NAMES)}.")
        if X.shape[1] != names["state"]:
            bad(
                f"initial_states must have shape (N, {names['state']}) for the plant's states; "
                f"got {X.shape}."
            )
        return {**names, "first": data["T_mean"].shape[0], "second": data["M_mean"].shape[0]}
    n = data["T_mean"].shape[0]  # the fit's stage count sets every other shape
    if n < 3 or X.shape[1] != 2 * n:
        bad(
            f"initial_states must have shape (N, 2n) = (N, {2 * n}) for the fitted {n}-stage "
            f"column (T_mean); got {X.shape}."
        )
    return {
        "state": 2 * n,
        "measurement": n + 5,
        "input": 2,
        "disturbance": 3,
        "first": n,
        "second": n,
    }


_NAMES = ("state", "input", "disturbance", "measurement")


def _check_arrays(data, meta, bad) -> None:
    """Every array's shape consistent with the plant's sizes, and the points finite."""
    s = _sizes(data, meta, bad)
    X = data["initial_states"]
    N, a, b = X.shape[0], s["first"], s["second"]
    checks = {
        "noise": (N, s["measurement"]),
        "T_mean": (a,),
        "T_cov": (a, a),
        "M_mean": (b,),
        "M_cov": (b, b),
        "T_points": (N, a),
        "M_points": (N, b),
        "T_target_corr": (a, a),
        "M_target_corr": (b, b),
    }
    for key, shape in checks.items():
        if data[key].shape != shape:
            bad(
                f"{key} must have shape {shape} (from initial_states {X.shape}); "
                f"got {data[key].shape}."
            )
    K = data["trajectory_t"].shape[0]
    for key, shape in (
        ("trajectory_z", (K, s["state"])),
        ("trajectory_u", (K, s["input"])),
        ("trajectory_d", (K, s["disturbance"])),
    ):
        if data[key].shape != shape:
            bad(f"{key} must have shape {shape}; got {data[key].shape}.")
    for key in ("initial_states", "noise", "T_mean", "T_cov", "M_mean", "M_cov"):
        if not np.all(np.isfinite(data[key])):
            bad(f"{key} contains non-finite values.")


def _from_arrays(data, meta, bad) -> OperatingRegion:
    fit = RegionFit(
        T_mean=data["T_mean"],
        T_cov=data["T_cov"],
        M_mean=data["M_mean"],
        M_cov=data["M_cov"],
        truncation=float(meta.get("truncation", 3.0)),
    )
    trajectory = RegionTrajectory(
        t=data["trajectory_t"],
        z=data["trajectory_z"],
        u=data["trajectory_u"],
        d=data["trajectory_d"],
        kept=data["trajectory_kept"].astype(bool),
        solve_seconds=data["solve_seconds"],
        solve_iterations=data["solve_iterations"],
        solve_success=data["solve_success"].astype(bool),
    )
    try:
        sequence = DisturbanceSequence(data["sequence_times"], data["sequence_values"])
    except ValueError as err:
        bad(f"sequence: {err}")
    return OperatingRegion(
        **{key: data[key] for key in POINT_KEYS},
        fit=fit,
        trajectory=trajectory,
        sequence=sequence,
        metadata=meta,
    )
