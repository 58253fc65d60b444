"""Output-feedback policies u = κ(y) and u = κ(y, c) (paper §5.2.1, eq. (control-policy)).

Every policy maps the **full** vector of the candidate measurements as the policy sees them
(``plant.measurements(z, d) + η``, shape ``(n_measurements,)``, 30 for the paper's column) to
bounded inputs u (n_u,). Which entries a policy actually uses is its
:attr:`AbstractPolicy.selection`, so the closed loop, the noise and the training never depend on
the selection.

* :class:`MLPPolicy` is the paper's network, static: a diagonal input gain ``H``, one hidden
  sigmoid layer and a sigmoid output layer mapped into the plant's
  :meth:`~distil_jax.AbstractPlant.policy_output_bounds` (for the column (½u_max, u_max), as in
  the paper). Initialisation and the reasons for it: docs/training.md ("Policies").
* :class:`StatefulMLPPolicy` carries internal states c integrated with the plant in the same ODE
  (:class:`AbstractStatefulPolicy`): the form an integrating or memory policy needs.
* :class:`~distil_jax.OffsetFreePolicy` (:mod:`distil_jax.offset_free`) is stateful too: clamped
  integrators of learned controlled variables, offset-free by structure (docs/offset_free.md).

Your own policy: subclass :class:`AbstractPolicy` (a ``selection`` field and ``__call__(y)``) or
:class:`AbstractStatefulPolicy` (``output(y, c)``, ``state_rhs(y, c)``, ``n_controller_states``).
What is trained is every inexact-array field (:func:`trainable_params`): keep constants as
Python numbers, tuples or static fields. The inputs must stay within the plant's bounds by
construction; the continuous closed loop does not check them.
"""

from __future__ import annotations

import abc
import numbers
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from . import _numerics  # noqa: F401  (float64)
from .measurements import MeasurementSelection, select_measurements
from .plant import AbstractPlant

__all__ = [
    "AbstractPolicy",
    "AbstractStatefulPolicy",
    "MLPPolicy",
    "StatefulMLPPolicy",
    "sigmoid",
    "trainable_params",
    "policy_with_params",
]


class AbstractPolicy(eqx.Module):
    """An output-feedback policy: full candidate measurements y (m,) → inputs u (n_u,).

    Concrete policies provide ``selection`` (a :class:`MeasurementSelection`, the measurements
    the policy reads) and ``__call__``. The returned inputs must lie within the plant's input
    bounds for every parameter value (enforce it by construction, e.g. with a sigmoid output).

    A policy may carry internal states c (:class:`AbstractStatefulPolicy`): the closed loop then
    integrates dc/dt = :meth:`state_rhs` (y, c) with the plant and applies u = :meth:`output`
    (y, c). A static policy has none: its ``output`` is ``__call__`` and it costs nothing extra.
    """

    selection: eqx.AbstractVar[MeasurementSelection]

    @abc.abstractmethod
    def __call__(self, y: Float[Array, " m"]) -> Float[Array, " nu"]:
        """Inputs u from the full (noisy) candidate-measurement vector ``y``."""

    def batch(self, ys: Float[Array, "m B"]) -> Float[Array, "nu B"]:
        """The policy applied to B measurement vectors at once, one member per COLUMN.

        This is how the joint batch solve calls the policy. The default is ``jax.vmap`` over the
        columns, so a custom policy needs only ``__call__``; override it with a matrix form when
        that is faster (as :class:`MLPPolicy` does), keeping column b equal to ``self(ys[:, b])``.
        """
        return jax.vmap(self, in_axes=1, out_axes=1)(ys)

    # ------------------------------------------------------------------ internal states
    @property
    def n_controller_states(self) -> int:
        """Number of internal states c (0: a static policy)."""
        return 0

    def initial_controller_state(self) -> Float[Array, " nc"]:
        """c at the start of a run (zeros by default)."""
        return jnp.zeros((self.n_controller_states,), jnp.float64)

    def output(self, y: Float[Array, " m"], c: Float[Array, " nc"]) -> Float[Array, " nu"]:
        """u = κ(y, c); a static policy ignores c."""
        return self(y)

    def state_rhs(self, y: Float[Array, " m"], c: Float[Array, " nc"]) -> Float[Array, " nc"]:
        """dc/dt (per minute); a static policy has no states."""
        return jnp.zeros((0,), jnp.float64)

    def output_batch(self, ys: Float[Array, "m B"], cs: Float[Array, "nc B"]):
        """:meth:`output` of B members as columns (default: ``batch`` or ``jax.vmap``)."""
        if self.n_controller_states == 0:
            return self.batch(ys)
        return jax.vmap(self.output, in_axes=(1, 1), out_axes=1)(ys, cs)

    def state_rhs_batch(self, ys: Float[Array, "m B"], cs: Float[Array, "nc B"]):
        """:meth:`state_rhs` of B members as columns (default: ``jax.vmap``)."""
        return jax.vmap(self.state_rhs, in_axes=(1, 1), out_axes=1)(ys, cs)

    @property
    def measurement_names(self) -> tuple[str, ...]:
        """Names of the measurements the policy reads, in its input order."""
        return self.selection.names

    @property
    def n_inputs(self) -> int:
        """Number of measurements the policy reads."""
        return len(self.selection)


class AbstractStatefulPolicy(AbstractPolicy):
    """A policy with internal states c: dc/dt = f_c(y, c), u = κ(y, c).

    Concrete classes provide ``selection``, ``n_controller_states`` (a property or a static
    field), :meth:`output` and :meth:`state_rhs`. ``__call__(y)`` is the output at the initial
    state (what the policy does before its states have moved).
    """

    @abc.abstractmethod
    def output(self, y: Float[Array, " m"], c: Float[Array, " nc"]) -> Float[Array, " nu"]:
        """u = κ(y, c)."""

    @abc.abstractmethod
    def state_rhs(self, y: Float[Array, " m"], c: Float[Array, " nc"]) -> Float[Array, " nc"]:
        """dc/dt (per minute)."""

    def __call__(self, y: Float[Array, " m"]) -> Float[Array, " nu"]:
        return self.output(y, self.initial_controller_state())

    def batch(self, ys: Float[Array, "m B"]) -> Float[Array, "nu B"]:
        c0 = self.initial_controller_state()
        cs = jnp.broadcast_to(c0[:, None], (c0.shape[0], jnp.shape(ys)[1]))
        return self.output_batch(ys, cs)


def _glorot_uniform(key: PRNGKeyArray, fan_out: int, fan_in: int) -> Float[Array, "o i"]:
    # Glorot-uniform U(±sqrt(6/(fan_in + fan_out))) for a (fan_out, fan_in) weight.
    init = jax.nn.initializers.glorot_uniform(in_axis=-1, out_axis=-2)
    return init(key, (fan_out, fan_in), jnp.float64)


def _output_bias(plant: AbstractPlant, W1, low, high, output_bias: str):
    # b1 so that u = u⁰ when every hidden unit sits at its midpoint 0.5 ("nominal"), or 0.
    n_u = W1.shape[0]
    if output_bias == "zero":
        return jnp.zeros((n_u,), jnp.float64)
    frac = (np.asarray(plant.u_nominal, dtype=float) - low) / (high - low)
    if not np.all((frac > 0) & (frac < 1)):
        raise ValueError(
            "output_bias='nominal' needs the nominal inputs strictly inside the policy's output "
            f"box ({low.tolist()}, {high.tolist()}); got u_nominal = "
            f"{np.asarray(plant.u_nominal).tolist()}."
        )
    return jnp.asarray(np.log(frac / (1 - frac))) - 0.5 * jnp.sum(W1, axis=1)


def sigmoid(x: Float[Array, "..."]) -> Float[Array, "..."]:
    """The logistic function, evaluated as ½ + ½ tanh(x/2).

    The same function as ``jax.nn.sigmoid`` to round-off; this form is kept because the saved
    policies' closed-loop objectives are reproduced to 1e-10 with it, and the adaptive solve
    carries a last-bit change of the policy's output into the objective at about 1e-9.
    """
    return 0.5 + 0.5 * jnp.tanh(0.5 * x)


def _bounded(low, high, v):
    # low + (high − low)·σ(v); (n_u,) bounds broadcast along a trailing member axis if any. The
    # paper's box (½u_max, u_max) is written as the paper writes it, ½u_max·(1 + σ), so that the
    # saved policies reproduce their objectives operation for operation.
    col = lambda a: jnp.reshape(jnp.asarray(a), (-1,) + (1,) * (jnp.ndim(v) - 1))
    low, high = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
    if np.array_equal(low, 0.5 * high):
        return 0.5 * col(high) * (1.0 + sigmoid(v))
    return col(low) + col(high - low) * sigmoid(v)


class MLPPolicy(AbstractPolicy):
    """The paper's policy (eq. (control-policy)): two sigmoid layers behind a diagonal gain H.

    ``u = low + (high − low)·σ(W1 σ(W0 (H ∘ ζ) + b0) + b1)`` with ζ the selected measurements and
    (low, high) = ``plant.policy_output_bounds()`` (for the column (½u_max, u_max): the paper's
    ½u_max(1 + σ)).

    **Arguments:** ``plant`` (a :class:`~distil_jax.AbstractPlant`, e.g. the column), ``key``,
    ``names`` (the measurements read, all when None; e.g. ``["T5", "T10", "T16", "T21"]``),
    ``width`` (hidden width), ``output_bias`` (``"nominal"``: u = u⁰ at the hidden midpoint,
    or ``"zero"``). Initialisation in docs/training.md ("Policies").
    """

    selection: MeasurementSelection
    H: Float[Array, " k"]
    W0: Float[Array, "w k"]
    b0: Float[Array, " w"]
    W1: Float[Array, "nu w"]
    b1: Float[Array, " nu"]
    u_low: tuple[float, ...] = eqx.field(static=True)
    u_high: tuple[float, ...] = eqx.field(static=True)
    n_candidates: int = eqx.field(static=True)

    def __init__(
        self,
        plant: AbstractPlant,
        key: PRNGKeyArray,
        names: Sequence[str] | None = None,
        width: int = 30,
        output_bias: str = "nominal",
    ):
        layers = _two_layers(plant, jax.random.split(key), names, width, 0, output_bias)
        for name, value in layers.items():
            setattr(self, name, value)

    @property
    def width(self) -> int:
        return self.W0.shape[0]

    @property
    def u_max(self) -> tuple[float, ...]:
        """The upper end of the output box."""
        return self.u_high

    def __call__(self, y: Float[Array, " m"]) -> Float[Array, " nu"]:
        _check_measurements(y, self.n_candidates, batch=False)
        return self._layers(jnp.asarray(y))

    def batch(self, ys: Float[Array, "m B"]) -> Float[Array, "nu B"]:
        """B measurement vectors (one per column) at once, as matrix products."""
        _check_measurements(ys, self.n_candidates, batch=True)
        return self._layers(jnp.asarray(ys))

    def _layers(self, ys: Float[Array, "m ..."]) -> Float[Array, "nu ..."]:
        # The one definition of the network, for one vector (m,) or members as columns (m, B).
        col = lambda v: jnp.reshape(v, jnp.shape(v) + (1,) * (ys.ndim - 1))
        zeta = _selected(self.selection, ys)
        h = sigmoid(self.W0 @ (col(self.H) * zeta) + col(self.b0))
        return _bounded(self.u_low, self.u_high, self.W1 @ h + col(self.b1))


class StatefulMLPPolicy(AbstractStatefulPolicy):
    """An MLP policy with ``n_memory`` internal states c that it integrates itself.

    ``h = σ(W0 [H ∘ ζ; c] + b0)``, ``u = low + (high − low)·σ(W1 h + b1)``,
    ``dc/dt = Wc h + bc``: the hidden layer sees the selected measurements and the states, and
    the states integrate a learned combination of the hidden units (an integrator when that
    combination tracks an error). ``bc`` starts so that dc/dt = 0 at the hidden midpoint and
    ``Wc`` small (``memory_scale``), so an untrained policy behaves like a static one. Same
    arguments as :class:`MLPPolicy`, plus ``n_memory`` ≥ 1.
    """

    selection: MeasurementSelection
    H: Float[Array, " k"]
    W0: Float[Array, "w k+nc"]
    b0: Float[Array, " w"]
    W1: Float[Array, "nu w"]
    b1: Float[Array, " nu"]
    Wc: Float[Array, "nc w"]
    bc: Float[Array, " nc"]
    u_low: tuple[float, ...] = eqx.field(static=True)
    u_high: tuple[float, ...] = eqx.field(static=True)
    n_candidates: int = eqx.field(static=True)
    n_memory: int = eqx.field(static=True)

    def __init__(
        self,
        plant: AbstractPlant,
        key: PRNGKeyArray,
        names: Sequence[str] | None = None,
        width: int = 30,
        n_memory: int = 2,
        output_bias: str = "nominal",
        memory_scale: float = 0.01,
    ):
        if not isinstance(n_memory, numbers.Integral) or isinstance(n_memory, bool) or n_memory < 1:
            raise ValueError(f"n_memory must be a positive integer; got {n_memory!r}.")
        nc = int(n_memory)
        k0, k1, k2 = jax.random.split(key, 3)
        layers = _two_layers(plant, (k0, k1), names, width, nc, output_bias)
        for name, value in layers.items():
            setattr(self, name, value)
        self.Wc = float(memory_scale) * _glorot_uniform(k2, nc, int(width))
        self.bc = -0.5 * jnp.sum(self.Wc, axis=1)
        self.n_memory = nc

    @property
    def n_controller_states(self) -> int:
        return self.n_memory

    @property
    def width(self) -> int:
        return self.W0.shape[0]

    def _hidden(self, ys, cs):
        col = lambda v: jnp.reshape(v, jnp.shape(v) + (1,) * (ys.ndim - 1))
        zeta = col(self.H) * _selected(self.selection, ys)
        return sigmoid(self.W0 @ jnp.concatenate([zeta, cs]) + col(self.b0)), col

    def output(self, y, c):
        _check_measurements(y, self.n_candidates, batch=jnp.ndim(y) == 2)
        h, col = self._hidden(jnp.asarray(y), jnp.asarray(c))
        return _bounded(self.u_low, self.u_high, self.W1 @ h + col(self.b1))

    def state_rhs(self, y, c):
        _check_measurements(y, self.n_candidates, batch=jnp.ndim(y) == 2)
        h, col = self._hidden(jnp.asarray(y), jnp.asarray(c))
        return self.Wc @ h + col(self.bc)

    # The formulas broadcast along a trailing member axis: the batch forms are the same code.
    def output_batch(self, ys, cs):
        return self.output(ys, cs)

    def state_rhs_batch(self, ys, cs):
        return self.state_rhs(ys, cs)


def _two_layers(plant: AbstractPlant, keys, names, width, n_extra: int, output_bias: str) -> dict:
    """The fields of the two-layer sigmoid network: selection, H, W0 (over the selected
    measurements and ``n_extra`` more inputs), b0, W1, b1 and the output box."""
    _check_width(width)
    if output_bias not in ("nominal", "zero"):
        raise ValueError(f"output_bias must be 'nominal' or 'zero'; got {output_bias!r}.")
    selection = select_measurements(plant, names)
    k, w = len(selection), int(width)
    low, high = (np.asarray(b, dtype=float) for b in plant.policy_output_bounds())
    W1 = _glorot_uniform(keys[1], plant.n_inputs, w)
    return {
        "selection": selection,
        "H": jnp.ones((k,), jnp.float64),
        "W0": _glorot_uniform(keys[0], w, k + n_extra),
        "b0": jnp.zeros((w,), jnp.float64),
        "W1": W1,
        "b1": _output_bias(plant, W1, low, high, output_bias),
        "u_low": tuple(float(v) for v in low),
        "u_high": tuple(float(v) for v in high),
        "n_candidates": plant.n_measurements,
    }


def _check_width(width) -> None:
    if not isinstance(width, numbers.Integral) or isinstance(width, bool) or width <= 0:
        raise ValueError(f"policy width must be a positive integer; got {width!r}.")


def _check_measurements(y, n_candidates: int, batch: bool) -> None:
    if batch:
        if jnp.ndim(y) != 2 or jnp.shape(y)[0] != n_candidates:
            raise ValueError(
                f"policy.batch takes the candidate measurements of B members as columns, shape "
                f"({n_candidates}, B); got shape {jnp.shape(y)}."
            )
    elif jnp.shape(y) != (n_candidates,):
        raise ValueError(
            f"the policy takes the full candidate-measurement vector of shape "
            f"({n_candidates},); got shape {jnp.shape(y)}. Use jax.vmap or .batch for batches."
        )


def _selected(selection: MeasurementSelection, ys):
    idx = selection.indices
    return ys if idx == tuple(range(ys.shape[0])) else ys[np.asarray(idx)]


def trainable_params(policy: AbstractPolicy):
    """θ̄: the inexact-array leaves of the policy (static fields such as ``u_max`` excluded)."""
    return eqx.filter(policy, eqx.is_inexact_array)


def policy_with_params(policy: AbstractPolicy, params) -> AbstractPolicy:
    """``policy`` with its trainable leaves replaced by ``params`` (:func:`trainable_params`)."""
    _, static = eqx.partition(policy, eqx.is_inexact_array)
    return eqx.combine(params, static)
