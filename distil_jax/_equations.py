"""The array namespaces plants are written over, and the column's balances written once.

Every model equation of the paper's §4.1 lives here and nowhere else. The functions take an
``ops`` object (:class:`ArrayOps`) that supplies the operations a model needs beyond ``+ - * /``
and slicing: ``concat`` (join 1-D pieces; scalars count as length 1), ``const`` (turn a NumPy
constant into the namespace's array), ``zeros``, and the elementwise ``exp``, ``log``,
``sqrt``. ``JAX_OPS`` below makes them ``jax.numpy`` functions; the CasADi side
(:mod:`distil_jax.nmpc.model`) passes CasADi's, so the NMPC and the JAX simulator integrate the
very same expressions. Nothing here imports JAX or CasADi at module level.

Index convention: stage ``i`` of the paper (1 = reboiler, ``n`` = condenser) is array index
``i - 1``.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol

import numpy as np


class ArrayOps(Protocol):
    """The few namespace operations the balances use (besides arithmetic and slicing)."""

    def concat(self, parts: list[Any]) -> Any: ...

    def const(self, value: np.ndarray) -> Any: ...

    def zeros(self, n: int) -> Any: ...

    def exp(self, x: Any) -> Any: ...

    def log(self, x: Any) -> Any: ...

    def sqrt(self, x: Any) -> Any: ...


class ColumnParams(NamedTuple):
    """Numbers of the column model in one flat record (arrays or scalars of one namespace).

    Stage vectors have length ``n_stages``; ``L0`` holds the nominal liquid flows of the
    trays ``2 … n-1`` (length ``n_stages - 2``).
    """

    n_stages: int
    feed_stage: int  # 1-based, paper's N_F
    alpha: Any
    tau_L: Any
    lam: Any
    M0: Any
    L0: Any
    V0: Any
    D_s: Any
    B_s: Any
    K_D: Any
    K_B: Any


def vle(x: Any, alpha: Any) -> Any:
    """Constant-relative-volatility equilibrium y = αx / (1 + (α − 1)x)."""
    return alpha * x / (1 + (alpha - 1) * x)


def column_flows(p: ColumnParams, z: Any, u: Any, d: Any, ops: ArrayOps) -> tuple[Any, ...]:
    """The internal flows ``(V, L_trays, D, B)``: vapour leaving stages 1..n-1, liquid leaving
    trays 2..n-1, distillate and bottoms (paper §4.1.1)."""
    n, nf = p.n_stages, p.feed_stage
    M = z[n : 2 * n]
    VB = u[1]
    F, qF = d[0], d[2]
    # Vapour leaving stages 1..n-1 (constant molar flow, feed vapour joins from N_F upwards).
    above_feed = ops.const((np.arange(1, n) >= nf).astype(float))
    V = VB + (1 - qF) * F * above_feed
    # Liquid leaving trays 2..n-1: linearised tray hydraulics with the K2 (λ) effect.
    L_trays = p.L0 + (M[1 : n - 1] - p.M0[1 : n - 1]) / p.tau_L + p.lam * (V[0 : n - 2] - p.V0)
    # Level control (LV configuration): product flows from the end holdups.
    D = p.D_s + p.K_D * (M[n - 1] - p.M0[n - 1])
    B = p.B_s + p.K_B * (M[0] - p.M0[0])
    return V, L_trays, D, B


def column_rhs(p: ColumnParams, z: Any, u: Any, d: Any, ops: ArrayOps) -> Any:
    """dz/dt of the LV-controlled column (paper §4.1.1–4.1.2; docs/model.md "Column").

    z = [x_1..x_n, M_1..M_n], u = [L_T, V_B], d = [F, z_F, q_F]. Returns [dx/dt, dM/dt].
    """
    n, nf = p.n_stages, p.feed_stage
    x = z[0:n]
    M = z[n : 2 * n]
    LT = u[0]
    F, zF = d[0], d[1]

    y = vle(x, p.alpha)
    V, L_trays, D, B = column_flows(p, z, u, d, ops)

    # Liquid falling from stage i+1 to stage i, for i = 1..n-1 (the last one is the reflux).
    L_down = ops.concat([L_trays, LT])
    zero = ops.zeros(1)
    L_in = ops.concat([L_down, zero])
    L_out = ops.concat([B, L_trays, LT + D])
    V_in = ops.concat([zero, V])
    V_out = ops.concat([V, zero])
    feed = ops.const((np.arange(1, n + 1) == nf).astype(float))

    x_above = ops.concat([x[1:n], zero])
    y_below = ops.concat([zero, y[0 : n - 1]])
    dM = L_in - L_out + V_in - V_out + F * feed
    dMx = L_in * x_above - L_out * x + V_in * y_below - V_out * y + F * zF * feed
    dx = (dMx - x * dM) / M
    return ops.concat([dx, dM])


def stage_cost(
    x_bottom: Any,
    x_top: Any,
    u: Any,
    u_ref: Any,
    x_bottom_ref: Any,
    x_top_ref: Any,
    input_weight: Any,
) -> Any:
    """Stage cost l of the paper's eq. (control-obj) (docs/model.md "Objective"), per minute."""
    du_L = u[0] - u_ref[0]
    du_V = u[1] - u_ref[1]
    return (
        (x_bottom - x_bottom_ref) ** 2
        + (x_top - x_top_ref) ** 2
        + input_weight * (du_V**2 + du_L**2)
    )


class _JaxOps:
    """``jax.numpy`` flavour of :class:`ArrayOps` (imported lazily).

    ``batch=None``: the balances of one column (stage vectors of shape (k,)). ``batch=B``: of B
    columns at once, members along the last axis — stage quantities are (k, B), per-member
    scalars (B,); the parameters' stage vectors must then carry a trailing unit axis
    (``Column.params(batched=True)``). Member b of the result is exactly the single-column
    result of member b: the same operations, broadcast.
    """

    def __init__(self, batch: int | None = None):
        self.batch = batch

    def _shape(self, n: int) -> tuple[int, ...]:
        return (n,) if self.batch is None else (n, self.batch)

    def concat(self, parts: list[Any]) -> Any:
        import jax.numpy as jnp

        return jnp.concatenate([jnp.reshape(q, self._shape(-1)) for q in parts])

    def const(self, value: np.ndarray) -> Any:
        import jax.numpy as jnp

        a = jnp.asarray(value)
        return a if self.batch is None else a[:, None]

    def zeros(self, n: int) -> Any:
        import jax.numpy as jnp

        return jnp.zeros(self._shape(n))

    def exp(self, x: Any) -> Any:
        import jax.numpy as jnp

        return jnp.exp(x)

    def log(self, x: Any) -> Any:
        import jax.numpy as jnp

        return jnp.log(x)

    def sqrt(self, x: Any) -> Any:
        import jax.numpy as jnp

        return jnp.sqrt(x)


JAX_OPS = _JaxOps()


def jax_batch_ops(batch: int) -> _JaxOps:
    """:class:`ArrayOps` for ``batch`` columns at once, members along the last axis."""
    return _JaxOps(batch)
