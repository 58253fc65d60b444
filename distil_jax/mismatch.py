"""Plant–model mismatch: the plant a controller meets differs from the model it was made for.

A :class:`Mismatch` is a multiplicative input-gain error g (the plant receives g ∘ u) and/or
plant parameters that differ from the model's, e.g. ``Mismatch(gain=(1.1, 0.9),
params={"alpha": 1.6})``; :meth:`Mismatch.apply` gives the true plant. The closed-loop functions
take it as ``mismatch=``: the controller is unchanged, only the simulated plant changes. With
``members=B`` it holds one mismatch per member of a batch (:class:`PlantMembers` is then the
true plant), and :class:`MismatchDistribution` draws such batches for training. docs/mismatch.md
has the Python and CLI forms.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from . import _numerics  # noqa: F401  (float64)
from ._numerics import is_concrete
from .plant import AbstractPlant

__all__ = ["InputGainPlant", "Mismatch", "MismatchDistribution", "PlantMembers", "with_mismatch"]


def _check_names(plant: AbstractPlant, names) -> None:
    valid = plant.parameter_names
    for name in names:
        if name not in valid:
            raise ValueError(
                f"unknown plant parameter {name!r} of {type(plant).__name__}; a mismatch may "
                f"change: {', '.join(valid)}."
            )


def _check_gain_values(gain) -> None:
    if gain is not None and is_concrete(gain):
        g = np.asarray(gain, dtype=float)
        if not np.all(np.isfinite(g) & (g > 0)):
            raise ValueError(f"the gain error must be finite and > 0 (g ∘ u); got {g.tolist()}.")


def _with_params(plant: AbstractPlant, params: dict) -> AbstractPlant:
    """``plant`` with the fields ``params`` replaced (values already of the fields' shapes)."""
    if not params:
        return plant
    names = sorted(params)
    return eqx.tree_at(lambda p: [getattr(p, n) for n in names], plant, [params[n] for n in names])


class Mismatch(eqx.Module):
    """A plant–model mismatch: an input-gain error and/or plant parameters.

    **Arguments:**

    - ``gain``: g (n_u,), the plant receives g ∘ u (None: no gain error); with ``members=B``
      (B, n_u).
    - ``params``: ``{name: value}`` for any of the plant's ``parameter_names`` (the column's:
      ``alpha``, ``tau_L``, ``lam``, ``M0``, ``L0``, ``V0``, ``D_s``, ``B_s``, ``K_D``,
      ``K_B``); a value has the field's shape or is a scalar (broadcast over a stage vector);
      with ``members=B`` a leading axis of B.
    - ``members``: None for one mismatch, or B for one per member of a batch.

    Names, shapes and values are checked against a plant by :meth:`check` (and
    :meth:`apply`): an unknown name, a wrong shape, a non-finite or unphysical value (the
    plant's :meth:`~distil_jax.AbstractPlant.check_parameters`) or a gain ≤ 0 is a
    ValueError. Traced values are not checked.
    """

    gain: Float[Array, "... nu"] | None
    params: dict[str, Float[Array, "..."]]
    members: int | None = eqx.field(static=True)

    def __init__(self, gain=None, params=None, *, members: int | None = None):
        if members is not None and (
            not isinstance(members, numbers.Integral) or isinstance(members, bool) or members < 1
        ):
            raise ValueError(f"members must be None or a positive integer; got {members!r}.")
        self.members = None if members is None else int(members)
        self.gain = None if gain is None else jnp.asarray(gain, jnp.float64)
        params = {} if params is None else dict(params)
        if not all(isinstance(k, str) for k in params):
            raise ValueError(f"params must map parameter names to values; got {params!r}.")
        self.params = {k: jnp.asarray(v, jnp.float64) for k, v in params.items()}
        lead = () if self.members is None else (self.members,)
        if self.gain is not None and (
            self.gain.ndim != 1 + len(lead) or self.gain.shape[: len(lead)] != lead
        ):
            want = "(n_u,)" if not lead else f"({self.members}, n_u)"
            raise ValueError(f"gain must have shape {want}; got {self.gain.shape}.")
        for name, value in self.params.items():
            if value.shape[: len(lead)] != lead:
                raise ValueError(
                    f"params[{name!r}] must have a leading axis of {self.members} members; got "
                    f"shape {value.shape}."
                )
        _check_gain_values(self.gain)

    @property
    def is_nominal(self) -> bool:
        """No gain error and no parameter changed."""
        return self.gain is None and not self.params

    def __getitem__(self, index) -> Mismatch:
        """Member ``index`` (an int: one mismatch) or members ``index`` (a slice: a batch)."""
        if self.members is None:
            raise TypeError("a single Mismatch has no members to index; it has members=None.")
        take = lambda a: None if a is None else a[index]
        gain, params = take(self.gain), {k: take(v) for k, v in self.params.items()}
        if isinstance(index, slice):
            return Mismatch(gain, params, members=len(range(*index.indices(self.members))))
        return Mismatch(gain, params)

    def check(self, plant: AbstractPlant) -> None:
        """Raise ValueError unless this mismatch fits ``plant`` (class doc)."""
        _check_names(plant, self.params)
        nu = plant.n_inputs
        if self.gain is not None and self.gain.shape[-1] != nu:
            raise ValueError(
                f"the gain error has {self.gain.shape[-1]} factors; the plant has {nu} inputs "
                f"[{', '.join(plant.input_names)}]."
            )
        lead = 0 if self.members is None else 1
        for name, value in self.params.items():
            shape = jnp.shape(getattr(plant, name))
            if value.shape[lead:] not in ((), shape):
                raise ValueError(
                    f"params[{name!r}] must be a scalar or of {name}'s shape {shape}"
                    f"{' per member' if lead else ''}; got shape {value.shape}."
                )
        plant.check_parameters(self.params)

    def _field_values(self, plant: AbstractPlant) -> dict:
        lead = () if self.members is None else (self.members,)
        out = {}
        for name, value in self.params.items():
            shape = jnp.shape(getattr(plant, name))
            if value.ndim == len(lead):  # a scalar (per member): the same on every stage
                value = value.reshape(lead + (1,) * len(shape))
            out[name] = jnp.broadcast_to(value, lead + shape)
        return out

    def apply(self, plant: AbstractPlant) -> AbstractPlant:
        """The true plant: ``plant`` with this mismatch's parameters (:meth:`check` first).

        **Returns** the plant with those fields replaced, or, with ``members=B``, a
        :class:`PlantMembers` of the B true plants. The gain error is not part of the plant:
        the closed loop applies it (:meth:`gains`).
        """
        self.check(plant)
        values = self._field_values(plant)
        if self.members is None:
            return _with_params(plant, values)
        if not values:
            return plant
        return PlantMembers(plant, values)

    def gains(self, plant: AbstractPlant):
        """g: (n_u,), or (B, n_u) with ``members=B`` (ones without a gain error)."""
        nu = plant.n_inputs
        if self.gain is not None:
            return self.gain
        return jnp.ones((nu,) if self.members is None else (self.members, nu))

    def model(self, plant: AbstractPlant) -> AbstractPlant:
        """The model of a controller that knows this mismatch (one mismatch): the true plant
        (:meth:`apply`) with the gain error folded in (:class:`InputGainPlant`), e.g. for the
        mismatch-aware NMPC (:meth:`distil_jax.NMPC.mismatch_aware`)."""
        if self.members is not None:
            raise TypeError("model() takes one mismatch; this one has members.")
        true = self.apply(plant)
        return true if self.gain is None else InputGainPlant(true, self.gain)

    def to_json(self) -> dict:
        """``{"gain": [...] or None, "params": {name: value}}`` (concrete values), for reports."""
        as_list = lambda a: np.asarray(a, dtype=float).tolist()
        return {
            "gain": None if self.gain is None else as_list(self.gain),
            "params": {k: as_list(v) for k, v in sorted(self.params.items())},
        }


class _DerivedPlant(AbstractPlant):
    """A plant made from ``plant``: its names, bounds and checks are ``plant``'s."""

    plant: AbstractPlant

    state_names = property(lambda self: self.plant.state_names)
    input_names = property(lambda self: self.plant.input_names)
    disturbance_names = property(lambda self: self.plant.disturbance_names)
    measurement_names = property(lambda self: self.plant.measurement_names)
    u_nominal = property(lambda self: self.plant.u_nominal)
    u_min = property(lambda self: self.plant.u_min)
    u_max = property(lambda self: self.plant.u_max)
    d_nominal = property(lambda self: self.plant.d_nominal)
    d_min = property(lambda self: self.plant.d_min)
    d_max = property(lambda self: self.plant.d_max)

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return self.plant.parameter_names

    def check_parameters(self, params: dict) -> None:
        self.plant.check_parameters(params)

    def check_state_values(self, z, what: str = "z") -> None:
        self.plant.check_state_values(z, what)

    def is_physical(self, z):
        return self.plant.is_physical(z)

    def physical_disturbance_range(self):
        return self.plant.physical_disturbance_range()

    def noise_std_bound(self):
        return self.plant.noise_std_bound()

    def policy_output_bounds(self):
        return self.plant.policy_output_bounds()

    def initial_state(self):
        return self.plant.initial_state()


class InputGainPlant(_DerivedPlant):
    """``plant`` receiving g ∘ u: dz/dt = f(z, g ∘ u, d), l = l(z, g ∘ u); its names, bounds,
    measurements and checks are the plant's. The model of a controller that knows an input-gain
    error (:meth:`Mismatch.model`); :attr:`state_bounds` carries the column's state bounds to
    an NMPC built on it.

    **Raises** ValueError for a gain that is not finite and > 0 per input.
    """

    gain: tuple[float, ...] = eqx.field(static=True)

    def __init__(self, plant: AbstractPlant, gain):
        g = np.asarray(gain, dtype=float)
        if g.shape != (plant.n_inputs,):
            raise ValueError(f"gain must have one factor per input ({plant.n_inputs}); got {g}.")
        _check_gain_values(g)
        self.plant, self.gain = plant, tuple(float(v) for v in g)

    def _applied(self, u, ops):
        return ops.concat([g * u[i] for i, g in enumerate(self.gain)])

    def dynamics(self, z, u, d, ops):
        return self.plant.dynamics(z, self._applied(u, ops), d, ops)

    def outputs(self, z, d, ops):
        return self.plant.outputs(z, d, ops)

    def cost(self, z, u, ops):
        return self.plant.cost(z, self._applied(u, ops), ops)

    @property
    def state_bounds(self) -> dict:
        """``{"z_min": ..., "z_max": ...}`` for an NMPC: the column's 0 ≤ x ≤ 1, M ≥ 0, or
        none (empty) for another plant."""
        from .column import Column

        if not isinstance(self.plant, Column):
            return {}
        n = self.plant.n_stages
        return {"z_min": np.zeros(2 * n), "z_max": np.r_[np.ones(n), np.full(n, np.inf)]}

    def steady_state(self, u=None, d=None, **kwargs):
        """The plant's steady state at the applied input g ∘ u."""
        if u is not None:
            u = jnp.asarray(u) * jnp.asarray(self.gain)
        return self.plant.steady_state(u, d, **kwargs)


class PlantMembers(_DerivedPlant):
    """B versions of one plant that differ in some parameters: the true plants of a batch of
    mismatches (:meth:`Mismatch.apply` with ``members=B``).

    The batch methods (members as columns, as the closed loop's joint solve uses them)
    evaluate member b with its own parameters (``jax.vmap`` over the members);
    :meth:`member` gives one member's plant. Names, bounds and checks are the base plant's.
    The one-member model functions raise TypeError: they do not say which member.
    """

    params: dict[str, Float[Array, "B ..."]]

    def __init__(self, plant: AbstractPlant, params: dict):
        self.plant, self.params = plant, dict(params)

    @property
    def n_members(self) -> int:
        return int(jax.tree_util.tree_leaves(self.params)[0].shape[0])

    def member(self, b) -> AbstractPlant:
        """Member ``b``'s plant."""
        return _with_params(self.plant, {k: v[b] for k, v in self.params.items()})

    def with_params(self, params: dict) -> AbstractPlant:
        """The base plant with one member's ``params`` (under ``jax.vmap`` over members)."""
        return _with_params(self.plant, params)

    def _per_member(self, fn, args, out_axis: int, checked=None):
        B = self._check_batch(*(args if checked is None else checked))
        if B != self.n_members:
            raise ValueError(f"{B} columns given for {self.n_members} members.")
        one = lambda params, *a: fn(self.with_params(params), *a)
        return jax.vmap(one, in_axes=(0,) + (1,) * len(args), out_axes=out_axis)(self.params, *args)

    def rhs_batch(self, z, u, d):
        return self._per_member(lambda p, z, u, d: p.rhs(z, u, d), (z, u, d), 1)

    def measurements_batch(self, z, d):
        return self._per_member(lambda p, z, d: p.measurements(z, d), (z, d), 1, (z, None, d))

    def stage_cost_batch(self, z, u):
        return self._per_member(lambda p, z, u: p.stage_cost(z, u), (z, u), 0)

    def _one_member(self, *_):
        raise TypeError(
            "PlantMembers holds one plant per member: use the *_batch methods or member(b)."
        )

    dynamics = outputs = cost = _one_member


def with_mismatch(plant: AbstractPlant, mismatch: Mismatch | None, gain_error, batch=None):
    """``(true plant, gain error)`` for a closed-loop entry point given ``mismatch=`` and
    ``gain_error=`` (either may be None).

    ``batch``: None for one trajectory (then ``mismatch`` must be one mismatch), or the
    number of members B (a batched ``mismatch`` must have ``members=B``).

    **Raises** TypeError if ``mismatch`` is not a :class:`Mismatch`; ValueError if both give a
    gain error, the batch sizes differ, or the mismatch does not fit ``plant``
    (:meth:`Mismatch.check`).
    """
    if mismatch is None:
        return plant, gain_error
    if not isinstance(mismatch, Mismatch):
        raise TypeError(f"mismatch must be a Mismatch; got {type(mismatch).__name__}.")
    if gain_error is not None and mismatch.gain is not None:
        raise ValueError(
            "the gain error was given twice (gain_error and mismatch.gain); give one of them."
        )
    if mismatch.members is not None and batch is None:
        raise ValueError(
            f"one trajectory takes one mismatch; got one for each of {mismatch.members} members."
        )
    if mismatch.members is not None and mismatch.members != batch:
        raise ValueError(f"the mismatch has {mismatch.members} members; the batch has {batch}.")
    true = mismatch.apply(plant)
    return true, gain_error if mismatch.gain is None else mismatch.gain


def _pair(value, what: str) -> tuple[float, float]:
    if isinstance(value, numbers.Real):
        value = (value, value)
    try:
        low, high = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be (low, high) or one value; got {value!r}.") from None
    if not (math.isfinite(low) and math.isfinite(high) and low <= high):
        raise ValueError(f"{what} must be finite with low <= high; got ({low}, {high}).")
    return low, high


def _floats(value, what: str) -> tuple[float, ...] | None:
    if value is None:
        return None
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a sequence of numbers; got {value!r}.") from None
    if not out or not all(math.isfinite(v) and v > 0 for v in out):
        raise ValueError(f"{what} must be non-empty, finite and > 0; got {value!r}.")
    return out


@dataclasses.dataclass(frozen=True)
class MismatchDistribution:
    """Where a training run draws each member's mismatch from, afresh every iteration.

    **Arguments:**

    - ``gain_low``, ``gain_high``: each input's gain uniform in [low, high] (n_u each); or
    - ``gains``: a fixed list of gain errors ((g_1, …, g_nu), …), one drawn per member;
    - ``params``: ``{name: (low, high)}`` (or ``{name: value}``): the parameter uniform in
      [low, high] per member (a stage vector takes one value on every stage).

    Used as ``TrainingConfig(mismatch=...)``, e.g. gain errors in [0.9, 1.1]² and α in
    [1.6, 1.9]::

        config = dj.preset("all", mismatch=dj.MismatchDistribution(
            gain_low=(0.9, 0.9), gain_high=(1.1, 1.1), params={"alpha": (1.6, 1.9)}))
        result = dj.train(column, config, initial_states, seed=0)

    **Raises** ValueError for ranges that are not finite, ordered or (gains) positive; the
    names and the parameters' ranges are checked against the plant when training starts
    (:meth:`check`).
    """

    gain_low: tuple[float, ...] | None = None
    gain_high: tuple[float, ...] | None = None
    gains: tuple[tuple[float, ...], ...] | None = None
    params: Any = ()  # {name: (low, high)}; stored as ((name, low, high), ...) sorted by name

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)
        low, high = _floats(self.gain_low, "gain_low"), _floats(self.gain_high, "gain_high")
        if (low is None) != (high is None):
            raise ValueError("give both gain_low and gain_high, or neither.")
        if low is not None and (
            len(low) != len(high) or any(a > b for a, b in zip(low, high, strict=True))
        ):
            raise ValueError(
                f"gain_low and gain_high must have one entry per input and low <= high; got "
                f"{low} and {high}."
            )
        gains = None
        if self.gains is not None:
            if low is not None:
                raise ValueError(
                    "give a gain range (gain_low, gain_high) or a list gains, not both."
                )
            gains = tuple(_floats(g, "each of gains") for g in self.gains)
            if not gains or len({len(g) for g in gains}) != 1:
                raise ValueError(
                    f"gains must be a non-empty list of equal-length tuples; got {self.gains!r}."
                )
        items = self.params.items() if isinstance(self.params, dict) else self.params
        params = []
        for item in items:
            name, *rng = item
            rng = rng[0] if len(rng) == 1 else rng
            params.append((str(name), *_pair(rng, f"params[{name!r}]")))
        set_("gain_low", low)
        set_("gain_high", high)
        set_("gains", gains)
        set_("params", tuple(sorted(params)))

    @property
    def n_gains(self) -> int | None:
        """Number of gain factors (None without a gain error)."""
        if self.gain_low is not None:
            return len(self.gain_low)
        return None if self.gains is None else len(self.gains[0])

    def check(self, plant: AbstractPlant) -> None:
        """Raise ValueError unless the gains fit ``plant``'s inputs and the parameters are
        among its ``parameter_names`` with both ends of each range valid."""
        if self.n_gains is not None and self.n_gains != plant.n_inputs:
            raise ValueError(
                f"the mismatch distribution has {self.n_gains} gain factors; the plant has "
                f"{plant.n_inputs} inputs [{', '.join(plant.input_names)}]."
            )
        _check_names(plant, [name for name, _, _ in self.params])
        plant.check_parameters({name: np.array([lo, hi]) for name, lo, hi in self.params})

    def sample(self, key: PRNGKeyArray, members: int) -> Mismatch:
        """One mismatch per member: a :class:`Mismatch` with ``members``."""
        k_gain, k_params = jax.random.split(key)
        gain = None
        if self.gain_low is not None:
            low, high = jnp.asarray(self.gain_low), jnp.asarray(self.gain_high)
            u = jax.random.uniform(k_gain, (members, low.size), jnp.float64)
            gain = low + u * (high - low)
        elif self.gains is not None:
            table = jnp.asarray(self.gains, jnp.float64)
            gain = table[jax.random.randint(k_gain, (members,), 0, table.shape[0])]
        params = {}
        for (name, low, high), k in zip(
            self.params, jax.random.split(k_params, max(1, len(self.params))), strict=False
        ):
            params[name] = low + jax.random.uniform(k, (members,), jnp.float64) * (high - low)
        return Mismatch(gain, params, members=members)

    def to_json(self) -> dict:
        """The distribution as JSON-ready data (:meth:`from_json` reads it back)."""
        as_lists = lambda t: None if t is None else [list(g) for g in t]
        return {
            "gain_low": None if self.gain_low is None else list(self.gain_low),
            "gain_high": None if self.gain_high is None else list(self.gain_high),
            "gains": as_lists(self.gains),
            "params": {name: [lo, hi] for name, lo, hi in self.params},
        }

    @classmethod
    def from_json(cls, d: dict) -> MismatchDistribution:
        return cls(
            gain_low=d.get("gain_low"),
            gain_high=d.get("gain_high"),
            gains=d.get("gains"),
            params=d.get("params") or {},
        )
