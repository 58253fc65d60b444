"""Static output-feedback policies u = κ(y) (paper §5.2.1, eq. control-policy; SPEC §4).

Every policy maps the **full** vector of the candidate measurements as the policy sees them
(``column.measurements(z, d) + η``, shape ``(n_measurements,)`` = (30,) for the SPEC column) to
bounded inputs ``u = [L_T, V_B]`` (2,). Which entries a policy actually uses is its
:attr:`AbstractPolicy.selection`, so the closed loop, the noise and the training never depend on
the selection.

:class:`MLPPolicy` is the paper's network::

    u = ½·u_max ∘ (1 + σ(W1 σ(W0 (H ∘ ζ) + b0) + b1)),      ζ = selected measurements

with a trained diagonal input gain ``H`` (stored as the vector of its diagonal), one hidden sigmoid
layer of any width and a sigmoid output layer. Note what the paper's output transform implies: as
σ ∈ (0, 1), ``u`` lies in the open box (½u_max, u_max) = (1.375, 2.75) × (1.625, 3.25) kmol/min, a
subset of the input bounds [0, u_max]; the nominal inputs (2.564, 3.065) lie inside it.

Initialisation (the paper does not state one): weights Glorot-uniform,
``W ~ U(±sqrt(6/(fan_in + fan_out)))`` and ``b0 = 0`` (Flux.jl's defaults); ``H = 1``; the output
bias ``b1`` is set so that the policy returns the nominal inputs u⁰ when every hidden unit sits at
its midpoint 0.5 (``output_bias="nominal"``, the default): training then starts at the operating
point instead of at ¾·u_max, far from u⁰, which RMSProp's small steps take ~2000 iterations to
leave (measured: test objective after 400 iterations 0.035 vs 0.136 with ``b1 = 0``).
``output_bias="zero"`` gives Flux's zero bias. ``u_max`` is a
static field (a tuple), so it is never trained and never appears among the parameters θ̄ =
(H, W0, b0, W1, b1).

Users can plug in their own policy: subclass :class:`AbstractPolicy` (an Equinox module with a
``selection`` field and a ``__call__(y) -> u``) and it works with the closed loop
(:func:`~distil_jax.closed_loop.simulate` and friends, also sampled), with training
(``train(..., policy=...)``) and with the online forms that take any policy
(:class:`~distil_jax.online.JitPolicy`). The joint batch solve calls
:meth:`AbstractPolicy.batch` (members as columns), which defaults to ``jax.vmap`` of
``__call__``. Three things to know:

* **What is trained:** every inexact (floating-point) JAX array field of the module
  (:func:`trainable_params`, Equinox's convention). Keep constants out of θ̄ as Python numbers,
  tuples or ``eqx.field(static=True)``, as :class:`MLPPolicy` does with ``u_max``.
* **Bounds:** the inputs must stay within ``[u_min, u_max]`` for every parameter value, by
  construction (e.g. a sigmoid output). The continuous closed loop does not check them in its
  vector field (the solver's hot path); only Python controllers' outputs are checked.
* **Saving:** :func:`~distil_jax.policy_io.save_policy` stores :class:`MLPPolicy` modules (it
  rebuilds the architecture from its metadata); save your own with
  ``eqx.tree_serialise_leaves`` and rebuild the module yourself before
  ``eqx.tree_deserialise_leaves``.
"""

from __future__ import annotations

import abc
import math
import numbers
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from . import _numerics  # noqa: F401  (float64)
from .column import Column
from .measurements import MeasurementSelection, select_measurements

__all__ = ["AbstractPolicy", "MLPPolicy", "trainable_params", "policy_with_params"]


class AbstractPolicy(eqx.Module):
    """A static output-feedback policy: full candidate measurements (m,) → inputs u (2,).

    Concrete policies provide ``selection`` (a :class:`MeasurementSelection`, the measurements
    the policy reads) and ``__call__``. The returned inputs must lie within the column's input
    bounds for every parameter value (enforce it by construction, e.g. with a sigmoid output).
    """

    selection: eqx.AbstractVar[MeasurementSelection]

    @abc.abstractmethod
    def __call__(self, y: Float[Array, " m"]) -> Float[Array, " 2"]:
        """Inputs ``[L_T, V_B]`` from the full (noisy) candidate-measurement vector ``y``."""

    def batch(self, ys: Float[Array, "m B"]) -> Float[Array, "2 B"]:
        """The policy applied to B measurement vectors at once, one member per COLUMN.

        This is how the closed loop's joint batch solve calls the policy (members along the last
        axis, see :class:`~distil_jax.closed_loop.SolverOptions`). The default is
        ``jax.vmap(self)`` over the columns, so a custom policy needs only ``__call__``; override
        it with a matrix form when that is faster (as :class:`MLPPolicy` does), keeping column b
        equal to ``self(ys[:, b])``.
        """
        return jax.vmap(self, in_axes=1, out_axes=1)(ys)

    @property
    def measurement_names(self) -> tuple[str, ...]:
        """Names of the measurements the policy reads, in its input order."""
        return self.selection.names

    @property
    def n_inputs(self) -> int:
        """Number of measurements the policy reads."""
        return len(self.selection)


def sigmoid(x: Float[Array, "..."]) -> Float[Array, "..."]:
    """The logistic function 1 / (1 + e^−x), evaluated as ½ + ½ tanh(x/2): the same function (to
    4.4e-16 absolute), and on a (64, 32) float64 array 3.7 µs against 5.7 µs for
    ``jax.nn.sigmoid`` in a micro-benchmark on this CPU. In a whole minibatch-64 vector field the
    gain is small (the 30×30 matrix product dominates)."""
    return 0.5 + 0.5 * jnp.tanh(0.5 * x)


def _glorot_uniform(key: PRNGKeyArray, fan_out: int, fan_in: int) -> Float[Array, "o i"]:
    limit = math.sqrt(6.0 / (fan_in + fan_out))
    return jax.random.uniform(key, (fan_out, fan_in), jnp.float64, -limit, limit)


class MLPPolicy(AbstractPolicy):
    """The paper's policy (eq. control-policy): two sigmoid layers behind a diagonal gain H.

    ``MLPPolicy(column, key, names=None, width=30)``: ``names`` selects measurements by name
    (all 30 when None; e.g. ``["T5", "T10", "T16", "T21"]`` for κ_sel); ``width`` is the hidden
    width (30 for the 30-input policies, 150 for κ_sel in the paper).
    """

    selection: MeasurementSelection
    H: Float[Array, " k"]
    W0: Float[Array, "w k"]
    b0: Float[Array, " w"]
    W1: Float[Array, "2 w"]
    b1: Float[Array, " 2"]
    u_max: tuple[float, float] = eqx.field(static=True)
    n_candidates: int = eqx.field(static=True)

    def __init__(
        self,
        column: Column,
        key: PRNGKeyArray,
        names: Sequence[str] | None = None,
        width: int = 30,
        output_bias: str = "nominal",
    ):
        if not isinstance(width, numbers.Integral) or isinstance(width, bool) or width <= 0:
            raise ValueError(f"policy width must be a positive integer; got {width!r}.")
        if output_bias not in ("nominal", "zero"):
            raise ValueError(f"output_bias must be 'nominal' or 'zero'; got {output_bias!r}.")
        self.selection = select_measurements(column, names)
        k = len(self.selection)
        k0, k1 = jax.random.split(key)
        self.H = jnp.ones((k,), jnp.float64)
        self.W0 = _glorot_uniform(k0, int(width), k)
        self.b0 = jnp.zeros((int(width),), jnp.float64)
        self.W1 = _glorot_uniform(k1, 2, int(width))
        if output_bias == "zero":
            self.b1 = jnp.zeros((2,), jnp.float64)
        else:  # u = u⁰ when every hidden unit sits at its midpoint 0.5 (module doc)
            frac = 2.0 * np.asarray(column.u_nominal) / np.asarray(column.u_max) - 1.0
            if not np.all((frac > 0) & (frac < 1)):
                raise ValueError(
                    "output_bias='nominal' needs u_max/2 < u_nominal < u_max; got u_nominal="
                    f"{np.asarray(column.u_nominal)}, u_max={np.asarray(column.u_max)}."
                )
            self.b1 = jnp.asarray(np.log(frac / (1 - frac))) - 0.5 * jnp.sum(self.W1, axis=1)
        self.u_max = tuple(float(v) for v in np.asarray(column.u_max))
        self.n_candidates = column.n_measurements

    @property
    def width(self) -> int:
        return self.W0.shape[0]

    def __call__(self, y: Float[Array, " m"]) -> Float[Array, " 2"]:
        if jnp.shape(y) != (self.n_candidates,):
            raise ValueError(
                f"the policy takes the full candidate-measurement vector of shape "
                f"({self.n_candidates},); got shape {jnp.shape(y)}. Use jax.vmap or .batch for "
                "batches."
            )
        return self._layers(jnp.asarray(y))

    def batch(self, ys: Float[Array, "m B"]) -> Float[Array, "2 B"]:
        """B measurement vectors (one per column) at once, as matrix products."""
        if jnp.ndim(ys) != 2 or jnp.shape(ys)[0] != self.n_candidates:
            raise ValueError(
                f"policy.batch takes the candidate measurements of B members as columns, shape "
                f"({self.n_candidates}, B); got shape {jnp.shape(ys)}."
            )
        return self._layers(jnp.asarray(ys))

    def _layers(self, ys: Float[Array, "m ..."]) -> Float[Array, "2 ..."]:
        # The one definition of the network, for one vector (m,) or members as columns (m, B):
        # vectors of the parameters broadcast along the trailing member axis, if any.
        col = lambda v: jnp.reshape(v, jnp.shape(v) + (1,) * (ys.ndim - 1))
        idx = self.selection.indices
        zeta = ys if idx == tuple(range(ys.shape[0])) else ys[np.asarray(idx)]
        h = sigmoid(self.W0 @ (col(self.H) * zeta) + col(self.b0))
        out = sigmoid(self.W1 @ h + col(self.b1))
        return 0.5 * col(jnp.asarray(self.u_max)) * (1.0 + out)


def trainable_params(policy: AbstractPolicy):
    """θ̄: the inexact-array leaves of the policy (static fields such as ``u_max`` excluded)."""
    return eqx.filter(policy, eqx.is_inexact_array)


def policy_with_params(policy: AbstractPolicy, params) -> AbstractPolicy:
    """``policy`` with its trainable leaves replaced by ``params`` (:func:`trainable_params`)."""
    _, static = eqx.partition(policy, eqx.is_inexact_array)
    return eqx.combine(params, static)
