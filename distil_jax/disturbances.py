"""Piecewise-constant disturbance sequences d(t) (paper §4.2.2; docs/model.md).

For the column d = [F, z_F, q_F]; a sequence of any plant holds one value per disturbance.

A sequence is a list of change times (minutes, first = 0) and the values held from each change
until the next; the last row marks the end of the run (its values repeat the row before).

* :func:`generate_sequence` draws the paper's multi-level pseudo-random sequence from a seed
  (settings in :class:`SequenceSettings`).
* :func:`write_disturbances` / :func:`read_disturbances` store a sequence as CSV
  (``t,F,zF,qF`` for the column, docs/cli.md); reading validates the file and names the
  offending line.
* :func:`plot_disturbances` draws a sequence (paper Fig. 2) to a PNG.

**Start-up representation.** The column starts from the equimolar state with nominal
disturbances, and the first change happens at ``t_start`` = 15 min. In the CSV (and in
:class:`DisturbanceSequence`) that is the row ``t = 0`` holding the nominal values, then one row per
change from ``t = 15``; the nominal row is *not* one of the ``n_changes`` changes. After the last
change the values are held for one more drawn dwell time, and the final row (the end of the run)
repeats them. So a generated sequence has ``n_changes + 2`` rows and lasts
``t_start + Σ dwell`` (≈ 15 + 100 × 5.25 min on average; the paper's training run was 485 min).
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._io import atomic_write
from ._numerics import is_concrete
from .column import PHYSICAL_DISTURBANCE_RANGES
from .errors import UserInputError

__all__ = [
    "DisturbanceSequence",
    "SequenceSettings",
    "TRAINING_SEED",
    "TEST_SEED",
    "VALIDATION_SEED",
    "CSV_HEADER",
    "MAX_ROWS",
    "MAX_T_END",
    "MAX_CSV_BYTES",
    "amplitude_levels",
    "generate_sequence",
    "write_disturbances",
    "read_disturbances",
    "disturbances_to_csv",
    "plot_disturbances",
]

CSV_HEADER = ("t", "F", "zF", "qF")
DISTURBANCE_NAMES = ("F", "zF", "qF")
TRAINING_SEED = 1
"""Seed of the training sequence (the operating region, docs/training.md "Training")."""
TEST_SEED = 2
"""Seed of the test sequence (the controller comparison, docs/studies.md)."""
VALIDATION_SEED = 3
"""Seed of the validation sequence: every choice between training runs (a preset, a checkpoint,
a seed) is made on it, never on the test sequence (docs/training.md)."""


class DisturbanceSequence(eqx.Module):
    """d(t) held constant between change times (one row per change, as in the CSV).

    ``times``: (K,) increasing, ``times[0] == 0``, ``times[-1]`` = end of the run.
    ``values``: (K, n_d) rows, ``[F, z_F, q_F]`` for the column; row k holds on
    [times[k], times[k+1]). Values must be finite; a plant checks their physical range where the
    sequence is used (:meth:`~distil_jax.AbstractPlant.check_disturbance_values`).
    """

    times: Float[Array, " K"]
    values: Float[Array, "K nd"]

    def __init__(self, times, values):
        times = jnp.asarray(times, dtype=jnp.float64)
        values = jnp.asarray(values, dtype=jnp.float64)
        if times.ndim != 1 or times.shape[0] < 1:
            raise ValueError(f"times must be a non-empty 1-D array; got shape {times.shape}.")
        if values.ndim != 2 or values.shape[0] != times.shape[0] or values.shape[1] < 1:
            raise ValueError(
                f"values must have shape (len(times), n_d) = ({times.shape[0]}, n_d), one column "
                f"per disturbance (F, zF, qF for the column); got shape {values.shape}."
            )
        if is_concrete(times):
            t = np.asarray(times)
            if not np.all(np.isfinite(t)) or t[0] != 0.0 or np.any(np.diff(t) <= 0):
                raise ValueError(
                    "times must be finite, start at 0 and be strictly increasing; got "
                    f"{t[:5]}{'...' if t.size > 5 else ''}."
                )
        if is_concrete(values) and not np.all(np.isfinite(np.asarray(values))):
            k = int(np.argmax(~np.all(np.isfinite(np.asarray(values)), axis=1)))
            raise ValueError(f"DisturbanceSequence values must be finite; row {k} is not.")
        self.times = times
        self.values = values

    @classmethod
    def constant(cls, d, t_end: float) -> DisturbanceSequence:
        """Disturbances held at ``d`` from 0 to ``t_end``."""
        d = jnp.asarray(d, dtype=jnp.float64)
        return cls(jnp.array([0.0, float(t_end)]), jnp.stack([d, d]))

    @property
    def t_end(self) -> Float[Array, ""]:
        """End of the run (the last row's time)."""
        return self.times[-1]

    @property
    def jump_times(self) -> Float[Array, " K-2"]:
        """Interior change times, where d jumps (for a step-size controller's ``jump_ts``)."""
        return self.times[1:-1]

    @property
    def n_disturbances(self) -> int:
        return self.values.shape[1]

    def __call__(self, t) -> Float[Array, " nd"]:
        """d(t): the row of the last change at or before t (right-continuous)."""
        k = jnp.searchsorted(self.times, t, side="right") - 1
        return self.values[jnp.clip(k, 0, self.times.shape[0] - 1)]


# --------------------------------------------------------------------------- generator
@dataclass(frozen=True)
class SequenceSettings:
    """Settings of the multi-level pseudo-random sequence (paper §4.2.2).

    ``n_changes`` changes; before each the dwell time is drawn uniformly from ``n_dwell_levels``
    values linearly spaced in ``[dwell_min, dwell_max]`` minutes (the time until the next
    change, or until the end after the last one); at each change one disturbance is drawn
    uniformly and set to one of ``n_amplitude_levels`` values equally spaced over its range
    (:func:`amplitude_levels`). The first change is at ``t_start`` minutes.

    ``force_change`` (default True, a choice the paper leaves open): the new level is drawn from
    the levels *other than* the current value, so every change really changes the plant; with
    False the current level may be redrawn (a "change" that changes nothing).
    """

    n_changes: int = 100
    dwell_min: float = 0.5
    dwell_max: float = 10.0
    n_dwell_levels: int = 10
    n_amplitude_levels: int = 15
    t_start: float = 15.0
    force_change: bool = True

    def __post_init__(self):
        def is_int(v) -> bool:
            return isinstance(v, (int, np.integer)) and not isinstance(v, bool)

        if not is_int(self.n_changes) or self.n_changes < 1:
            raise ValueError(f"n_changes must be an integer >= 1; got {self.n_changes!r}.")
        if not is_int(self.n_dwell_levels) or self.n_dwell_levels < 1:
            raise ValueError(
                f"n_dwell_levels must be an integer >= 1; got {self.n_dwell_levels!r}."
            )
        if not is_int(self.n_amplitude_levels) or self.n_amplitude_levels < 2:
            raise ValueError(
                f"n_amplitude_levels must be an integer >= 2; got {self.n_amplitude_levels!r}."
            )
        lo, hi = float(self.dwell_min), float(self.dwell_max)
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
            raise ValueError(
                f"dwell times must satisfy 0 < dwell_min <= dwell_max; got {self.dwell_min!r}, "
                f"{self.dwell_max!r}."
            )
        if self.n_dwell_levels == 1 and lo != hi:
            raise ValueError("with n_dwell_levels = 1, dwell_min must equal dwell_max.")
        if not (math.isfinite(float(self.t_start)) and float(self.t_start) >= 0):
            raise ValueError(f"t_start must be a finite number >= 0; got {self.t_start!r}.")

    def dwell_levels(self) -> np.ndarray:
        """The dwell-time levels (minutes)."""
        return np.linspace(float(self.dwell_min), float(self.dwell_max), self.n_dwell_levels)

    def to_dict(self) -> dict:
        return asdict(self)


def _ranges(plant, d_min, d_max) -> tuple[np.ndarray, np.ndarray]:
    if plant is None and (d_min is None or d_max is None):
        raise ValueError(
            "give a plant (its d_min and d_max are the ranges) or both d_min and d_max."
        )
    lo = np.asarray(plant.d_min if d_min is None else d_min, dtype=float)
    hi = np.asarray(plant.d_max if d_max is None else d_max, dtype=float)
    if lo.ndim != 1 or lo.shape != hi.shape or lo.size < 1:
        raise ValueError(
            f"d_min and d_max must be 1-D of one length (n_d,); got {lo.shape} and {hi.shape}."
        )
    if np.any(~np.isfinite(lo)) or np.any(~np.isfinite(hi)) or np.any(lo >= hi):
        raise ValueError(f"disturbance ranges need finite d_min < d_max; got {lo} and {hi}.")
    return lo, hi


def amplitude_levels(n_levels: int = 15, plant=None, *, d_min=None, d_max=None) -> np.ndarray:
    """(n_d, n_levels) levels per disturbance, ``np.linspace(d_min[j], d_max[j], n_levels)``.

    Ranges from ``plant`` unless ``d_min`` and ``d_max`` are given.
    """
    lo, hi = _ranges(plant, d_min, d_max)
    return np.stack([np.linspace(lo[j], hi[j], int(n_levels)) for j in range(lo.size)])


def generate_sequence(
    seed: int,
    plant=None,
    settings: SequenceSettings | None = None,
    *,
    d_min=None,
    d_max=None,
    d_start=None,
) -> DisturbanceSequence:
    """The multi-level pseudo-random disturbance sequence (paper §4.2.2) from ``seed``.

    ``plant`` supplies the ranges (``d_min``, ``d_max``) and the start values (``d_nominal``)
    unless they are given. Uses ``numpy.random.default_rng(seed)``: the same seed and settings
    give the same sequence (and the same CSV bytes). Layout: see the module docstring.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer; got {seed!r}.")
    s = SequenceSettings() if settings is None else settings
    if not isinstance(s, SequenceSettings):
        raise ValueError(f"settings must be a SequenceSettings; got {type(s).__name__}.")
    levels = amplitude_levels(s.n_amplitude_levels, plant, d_min=d_min, d_max=d_max)
    n_d = levels.shape[0]
    if d_start is None:
        if plant is None:
            raise ValueError("give a plant (its d_nominal is the start) or d_start.")
        d_start = plant.d_nominal
    current = np.asarray(d_start, dtype=float).copy()
    if current.shape != (n_d,) or not np.all(np.isfinite(current)):
        raise ValueError(f"d_start must be {n_d} finite values; got {d_start!r}.")

    rng = np.random.default_rng(int(seed))
    dwell = s.dwell_levels()
    times, rows = [0.0], [current.copy()]
    t = float(s.t_start)
    for _ in range(s.n_changes):
        j = int(rng.integers(n_d))
        choices = np.arange(s.n_amplitude_levels)
        if s.force_change:
            choices = choices[levels[j] != current[j]]
        current[j] = levels[j, int(rng.choice(choices))]
        if t == 0.0:  # t_start = 0: the first change replaces the start row
            rows[0] = current.copy()
        else:
            times.append(t)
            rows.append(current.copy())
        t = t + float(dwell[int(rng.integers(s.n_dwell_levels))])
    times.append(t)
    rows.append(current.copy())
    return DisturbanceSequence(np.array(times), np.array(rows))


# --------------------------------------------------------------------------- CSV
def _fmt(v: float) -> str:
    return repr(float(v))  # shortest string that round-trips exactly


def _header(names, n_d: int | None = None) -> tuple[str, ...]:
    names = tuple(names)
    if n_d is not None and len(names) != n_d:
        raise ValueError(
            f"the sequence has {n_d} disturbances but {len(names)} names were given: {names}."
        )
    return ("t", *names)


def disturbances_to_csv(seq: DisturbanceSequence, names=DISTURBANCE_NAMES) -> str:
    """The CSV text of ``seq``: header ``t,<names>`` (``t,F,zF,qF`` for the column, docs/cli.md),
    values printed round-trip exact."""
    t = np.asarray(seq.times, dtype=float)
    v = np.asarray(seq.values, dtype=float)
    lines = [",".join(_header(names, v.shape[1]))]
    lines += [",".join(_fmt(a) for a in (t[k], *v[k])) for k in range(t.shape[0])]
    return "\n".join(lines) + "\n"


def write_disturbances(
    path, seq: DisturbanceSequence, *, force: bool = True, names=DISTURBANCE_NAMES
) -> Path:
    """Write ``seq`` to ``path`` as CSV (atomically: a temporary file, then rename); ``names``:
    the disturbances' names in the header (a plant's ``disturbance_names``).

    The file must be readable back: the last row must repeat the one before it (the end-of-run
    marker). ``force=False`` refuses to overwrite an existing file.
    """
    path = Path(path)
    if not force and path.exists():
        raise FileExistsError(f"{path} exists; pass force=True to overwrite it.")
    text = disturbances_to_csv(seq, names)
    _parse_csv(text, str(path), names=names)  # never write a file read_disturbances rejects
    atomic_write(path, text)
    return path


#: Most rows a disturbance CSV may have (a generated sequence has 102).
MAX_ROWS = 1_000_000
#: Latest time, in minutes, a disturbance CSV may reach (about 69 days; the paper's runs last
#: about 500 min). A run's arrays and output rows grow with it.
MAX_T_END = 100_000.0
#: Largest disturbance CSV, in bytes, that is read.
MAX_CSV_BYTES = 128 * 2**20


def read_disturbances(
    path, *, d_min=None, d_max=None, names=DISTURBANCE_NAMES
) -> DisturbanceSequence:
    """Read a disturbance CSV (docs/cli.md), validating it; errors name the file and the line.

    Checked: the file is at most :data:`MAX_CSV_BYTES` bytes (before it is read); the header is
    exactly ``t,<names>`` (``t,F,zF,qF`` by default); every row has one finite number per
    column; the first row is at t = 0; times strictly increase up to at most :data:`MAX_T_END`
    minutes; at most :data:`MAX_ROWS` rows; the column's disturbances lie in their physical
    ranges F ≥ 0, 0 ≤ zF ≤ 1, 0 ≤ qF ≤ 1 (and, if given, ``d_min ≤ d ≤ d_max``); at least two
    rows; the last row (the end of the run) repeats the values of the row before it. Blank lines
    at the end are ignored. Raises :class:`~distil_jax.errors.UserInputError` (a ValueError) or
    FileNotFoundError.
    """
    path = Path(path)
    if path.is_dir():
        raise UserInputError(f"disturbance file {path} is a directory; give a CSV file.")
    if not path.is_file():
        raise FileNotFoundError(f"disturbance file {path} does not exist.")
    size = path.stat().st_size
    if size > MAX_CSV_BYTES:
        raise UserInputError(
            f"disturbance file {path} has {size:,} bytes, more than the {MAX_CSV_BYTES:,} a "
            f"sequence may have (at most {MAX_ROWS:,} rows up to t = {MAX_T_END:g} min)."
        )
    try:
        text = path.read_text(encoding="utf-8-sig")  # a leading BOM (spreadsheet export) is fine
    except UnicodeDecodeError as err:
        raise UserInputError(
            f"disturbance file {path} is not UTF-8 text ({err.reason} at byte {err.start}); save "
            "it as a UTF-8 CSV with the header t,F,zF,qF."
        ) from None
    times, values = _parse_csv(text, str(path), d_min=d_min, d_max=d_max, names=names)
    return DisturbanceSequence(times, values)


def _csv_rows(text: str, fail):
    """``(line, row)`` for every row of ``text`` but blank ones at the end (csv's errors, e.g. an
    over-long field, become ``fail``)."""
    reader = csv.reader(io.StringIO(text))
    blank = None  # the first of the blank lines seen since the last row
    while True:
        try:
            row = next(reader)
        except StopIteration:
            return
        except csv.Error as err:
            fail(reader.line_num, f"not a valid CSV row ({err}).")
        if all(not c.strip() for c in row):
            blank = blank or (reader.line_num, row)
            continue
        if blank is not None:
            yield blank
            blank = None
        yield reader.line_num, row


def _parse_csv(text: str, name: str, *, d_min=None, d_max=None, names=DISTURBANCE_NAMES):
    header_names = _header(names)
    lo = None if d_min is None else np.asarray(d_min, float)
    hi = None if d_max is None else np.asarray(d_max, float)

    def fail(line: int, msg: str):
        raise UserInputError(f"{name}: line {line}: {msg}")

    rows = _csv_rows(text, fail)
    first = next(rows, None)
    if first is None:
        fail(1, f"empty file; expected the header {','.join(header_names)}.")
    header = [c.strip() for c in first[1]]
    if header != list(header_names):
        fail(first[0], f"header must be {','.join(header_names)}; got {','.join(first[1])!r}.")
    times, values, line = [], [], first[0]
    for line, row in rows:
        if len(times) == MAX_ROWS:
            fail(line, f"more than the {MAX_ROWS:,} rows a sequence may have.")
        if len(row) != len(header_names):
            fail(
                line,
                f"expected {len(header_names)} comma-separated values "
                f"({','.join(header_names)}); got {len(row)}.",
            )
        try:
            nums = [float(c) for c in row]
        except ValueError:
            fail(line, f"values must be numbers; got {','.join(row)!r}.")
        if not all(math.isfinite(v) for v in nums):
            fail(line, f"values must be finite; got {','.join(row)!r}.")
        t, d = nums[0], nums[1:]
        if not times and t != 0.0:
            fail(line, f"the first row must be at t = 0 (the start of the run); got t = {t!r}.")
        if times and not t > times[-1]:
            fail(line, f"times must strictly increase; t = {t!r} follows t = {times[-1]!r}.")
        if t > MAX_T_END:
            fail(line, f"t = {t!r} min is past the {MAX_T_END:g} min a sequence may last.")
        for j, key in enumerate(header_names[1:]):
            a, b = PHYSICAL_DISTURBANCE_RANGES.get(key, (-math.inf, math.inf))
            if not a <= d[j] <= b:
                fail(line, f"{key} = {d[j]!r} is outside its physical range [{a}, {b}].")
            if lo is not None and hi is not None and not lo[j] <= d[j] <= hi[j]:
                fail(line, f"{key} = {d[j]!r} is outside the range [{lo[j]}, {hi[j]}].")
        times.append(t)
        values.append(d)
    if len(times) < 2:
        fail(
            line + 1 if len(times) == 0 else line,
            "need at least two rows: the start (t = 0) and the end of the run.",
        )
    if values[-1] != values[-2]:
        fail(
            line,
            "the last row marks the end of the run and must repeat the values of the row "
            f"before it ({','.join(_fmt(v) for v in values[-2])}); got "
            f"{','.join(_fmt(v) for v in values[-1])}.",
        )
    return np.array(times), np.array(values)


# --------------------------------------------------------------------------- plot
def plot_disturbances(seq: DisturbanceSequence, path=None, *, plant=None, title=None):
    """Paper Fig. 2: each disturbance against time as a step plot (one panel each).

    Dashed lines mark the disturbance ranges of ``plant`` (the data's own range if None).
    Returns the matplotlib Figure; also saves it (PNG, 150 dpi) if ``path`` is given.
    """
    from matplotlib.figure import Figure

    t = np.asarray(seq.times)
    v = np.asarray(seq.values)
    n_d = v.shape[1]
    if plant is None:
        lo, hi = v.min(axis=0), v.max(axis=0)
    else:
        lo, hi = _ranges(plant, None, None)
    fig = Figure(figsize=(8, 2 * n_d), layout="constrained")
    axes = np.atleast_1d(fig.subplots(n_d, 1, sharex=True))
    if plant is not None:
        names = plant.disturbance_names
    else:
        names = DISTURBANCE_NAMES if n_d == 3 else tuple(f"d{j + 1}" for j in range(n_d))
    pretty = {"F": "$F$ [kmol/min]", "zF": "$z_F$ [-]", "qF": "$q_F$ [-]"}
    labels = [pretty.get(nm, nm) for nm in names]
    for j, ax in enumerate(axes):
        ax.step(t, v[:, j], where="post", color="C0", lw=1.2)
        for bound in (lo[j], hi[j]):
            ax.axhline(bound, color="k", ls="--", lw=0.7)
        ax.set_ylabel(labels[j])
        pad = 0.08 * (hi[j] - lo[j]) if hi[j] > lo[j] else 0.05 * max(abs(hi[j]), 1.0)
        ax.set_ylim(min(lo[j], v[:, j].min()) - pad, max(hi[j], v[:, j].max()) + pad)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time [min]")
    axes[-1].set_xlim(t[0], t[-1])
    axes[0].set_title(title or "Disturbance sequence")
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=150)
    return fig
