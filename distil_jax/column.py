"""The distillation column (paper §4.1, Table 1; docs/model.md "Column"): the paper's plant.

Physical parameters are array fields, so a column can be differentiated with respect to them or
batched over them; only the structure (``n_stages``, ``feed_stage``) is static. The balances come
from :mod:`distil_jax._equations`, the single source shared with the CasADi NMPC.
"""

from __future__ import annotations

import math
import numbers
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _equations
from ._numerics import as_f64, is_concrete
from .plant import AbstractPlant

__all__ = ["Column"]


def _check_scalar(name: str, value, *, low=None, low_open=False, high=None) -> None:
    """Raise ValueError if a concrete scalar parameter lies outside its valid range."""
    if not is_concrete(value):
        return
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"Column parameter {name!r} must be a number; got {value!r}.") from None
    bad = ~np.isfinite(arr)
    if low is not None:
        bad |= (arr <= low) if low_open else (arr < low)
    if high is not None:
        bad |= arr > high
    if np.any(bad):
        lo = "" if low is None else (f"> {low}" if low_open else f">= {low}")
        hi = "" if high is None else f"<= {high}"
        rng = "".join(f" and {s}" for s in (lo, hi) if s)
        raise ValueError(f"Column parameter {name!r} must be finite{rng}; got {value!r}.")


#: The valid range of each parameter of the balances (:func:`_check_scalar`'s keywords).
_PARAMETER_RANGES = {
    "alpha": dict(low=1.0, low_open=True),
    "tau_L": dict(low=0.0, low_open=True),
    "lam": {},
    "M0": dict(low=0.0, low_open=True),
    "L0": dict(low=0.0),
    "V0": dict(low=0.0),
    "D_s": dict(low=0.0),
    "B_s": dict(low=0.0),
    "K_D": dict(low=0.0),
    "K_B": dict(low=0.0),
}


class Column(AbstractPlant):
    """Binary distillation column in LV configuration with level control (paper §4.1).

    State ``z = [x_1..x_n, M_1..M_n]`` (light-component liquid mole fractions and holdups, kmol),
    inputs ``u = [L_T, V_B]`` (kmol/min), disturbances ``d = [F, z_F, q_F]``. Time in minutes.

    Every number is a keyword argument with the paper's default (docs/model.md), e.g.
    Skogestad's column A is
    ``Column(n_stages=41, feed_stage=21, alpha=1.5, LT_nominal=2.70629, VB_nominal=3.20629)``.
    ``L0`` (nominal liquid flows of trays 2..n-1) defaults to ``LT_nominal + q_F⁰ F⁰`` on trays
    at or below the feed and ``LT_nominal`` above it; ``V0`` (nominal vapour flow, used by the
    K2 term only) defaults to ``VB_nominal``.

    Its methods work inside ``jax.jit``, ``jax.vmap`` and ``jax.grad``. To jit a method on its
    own use ``eqx.filter_jit(col.rhs)`` or ``jax.jit(lambda z, u, d: col.rhs(z, u, d))``:
    ``jax.jit(col.rhs)`` fails with "unhashable type", because JAX hashes the function and an
    Equinox module's bound method hashes its array fields.
    """

    n_stages: int = eqx.field(static=True)
    feed_stage: int = eqx.field(static=True)
    alpha: Float[Array, ""]
    tau_L: Float[Array, ""]
    lam: Float[Array, ""]
    M0: Float[Array, " n"]
    L0: Float[Array, " n-2"]
    V0: Float[Array, ""]
    D_s: Float[Array, ""]
    B_s: Float[Array, ""]
    K_D: Float[Array, ""]
    K_B: Float[Array, ""]
    T_bL: Float[Array, ""]
    T_bH: Float[Array, ""]
    u_nominal: Float[Array, " 2"]
    u_min: Float[Array, " 2"]
    u_max: Float[Array, " 2"]
    d_nominal: Float[Array, " 3"]
    d_min: Float[Array, " 3"]
    d_max: Float[Array, " 3"]
    x_bottom_ref: Float[Array, ""]
    x_top_ref: Float[Array, ""]
    input_weight: Float[Array, ""]

    def __init__(
        self,
        n_stages: int = 25,
        feed_stage: int = 13,
        *,
        alpha=1.75,
        tau_L=0.063,
        lam=0.0,
        M0=0.5,
        L0=None,
        V0=None,
        D_s=0.5,
        B_s=0.5,
        K_D=10.0,
        K_B=10.0,
        T_bL=341.9,
        T_bH=357.4,
        LT_nominal=2.564,
        VB_nominal=3.065,
        u_min=(0.0, 0.0),
        u_max=(2.75, 3.25),
        d_nominal=(1.0, 0.5, 1.0),
        d_min=(0.8, 0.4, 0.8),
        d_max=(1.2, 0.6, 1.0),
        x_bottom_ref=0.01,
        x_top_ref=0.99,
        input_weight=1e-3,
    ):
        n = _check_structure(n_stages, feed_stage)
        self.n_stages = n
        self.feed_stage = int(feed_stage)
        _check_scalars(
            alpha=alpha,
            tau_L=tau_L,
            lam=lam,
            D_s=D_s,
            B_s=B_s,
            K_D=K_D,
            K_B=K_B,
            LT_nominal=LT_nominal,
            VB_nominal=VB_nominal,
            T_bL=T_bL,
            T_bH=T_bH,
        )
        self.alpha = as_f64(alpha, (), "alpha")
        self.tau_L = as_f64(tau_L, (), "tau_L")
        self.lam = as_f64(lam, (), "lam")
        self.M0 = as_f64(M0, (n,), "M0", broadcast=True)
        _check_scalar("M0", self.M0, low=0.0, low_open=True)
        self.u_nominal = as_f64((LT_nominal, VB_nominal), (2,), "u_nominal")
        self.d_nominal = as_f64(d_nominal, (3,), "d_nominal")
        if L0 is None:
            L0 = _default_L0(n, self.feed_stage, LT_nominal, self.d_nominal)
        self.L0 = as_f64(L0, (n - 2,), "L0", broadcast=True)
        _check_scalar("L0", self.L0, low=0.0)
        self.V0 = as_f64(VB_nominal if V0 is None else V0, (), "V0")
        _check_scalar("V0", self.V0, low=0.0)
        self.D_s = as_f64(D_s, (), "D_s")
        self.B_s = as_f64(B_s, (), "B_s")
        self.K_D = as_f64(K_D, (), "K_D")
        self.K_B = as_f64(K_B, (), "K_B")
        self.T_bL = as_f64(T_bL, (), "T_bL")
        self.T_bH = as_f64(T_bH, (), "T_bH")
        self.u_min = as_f64(u_min, (2,), "u_min")
        self.u_max = as_f64(u_max, (2,), "u_max")
        self.d_min = as_f64(d_min, (3,), "d_min")
        self.d_max = as_f64(d_max, (3,), "d_max")
        self.x_bottom_ref = as_f64(x_bottom_ref, (), "x_bottom_ref")
        self.x_top_ref = as_f64(x_top_ref, (), "x_top_ref")
        self.input_weight = as_f64(input_weight, (), "input_weight")
        _check_scalar("input_weight", self.input_weight, low=0.0)
        _check_ranges(self)
        _check_scalar("x_bottom_ref", self.x_bottom_ref, low=0.0, high=1.0)
        _check_scalar("x_top_ref", self.x_top_ref, low=0.0, high=1.0)

    # ------------------------------------------------------------------ sizes and names
    #: The parameters of the balances, which a plant–model mismatch may change
    #: (docs/mismatch.md); the boiling points only convert compositions to temperatures.
    parameter_names: ClassVar[tuple[str, ...]] = tuple(_PARAMETER_RANGES)
    input_names: ClassVar[tuple[str, ...]] = ("LT", "VB")
    disturbance_names: ClassVar[tuple[str, ...]] = ("F", "zF", "qF")

    @property
    def n_states(self) -> int:
        """Number of states, 2·n_stages."""
        return 2 * self.n_stages

    @property
    def state_names(self) -> tuple[str, ...]:
        """``x1..xn, M1..Mn``."""
        n = self.n_stages
        return tuple(f"x{i}" for i in range(1, n + 1)) + tuple(f"M{i}" for i in range(1, n + 1))

    @property
    def measurement_names(self) -> tuple[str, ...]:
        """The candidate measurements (docs/model.md): ``T1..Tn, F, TF, qF, M1, Mn``."""
        n = self.n_stages
        return tuple(f"T{i}" for i in range(1, n + 1)) + ("F", "TF", "qF", "M1", f"M{n}")

    @property
    def n_measurements(self) -> int:
        return self.n_stages + 5

    def params(self, batched: bool = False) -> _equations.ColumnParams:
        """The model numbers as the record the shared balances take.

        ``batched=True``: the stage vectors (``M0``, ``L0``) get a trailing unit axis, so that
        they broadcast against ``(k, B)`` arrays of B members (:meth:`rhs_batch`).
        """
        col = (lambda a: a[:, None]) if batched else (lambda a: a)
        return _equations.ColumnParams(
            n_stages=self.n_stages,
            feed_stage=self.feed_stage,
            alpha=self.alpha,
            tau_L=self.tau_L,
            lam=self.lam,
            M0=col(self.M0),
            L0=col(self.L0),
            V0=self.V0,
            D_s=self.D_s,
            B_s=self.B_s,
            K_D=self.K_D,
            K_B=self.K_B,
        )

    # ------------------------------------------------------------------ the model, written once
    def dynamics(self, z, u, d, ops):
        """dz/dt of the LV-controlled column (paper §4.1 eqs. (total-mb)–(VLE))."""
        return _equations.column_rhs(self.params(), z, u, d, ops)

    def outputs(self, z, d, ops):
        """``[T̄_1..T̄_n, F, T̄_F, q_F, M_1, M_n]`` with T̄ = (T − T_bL)/(T_bH − T_bL) = 1 − x and
        T̄_F = 1 − z_F (paper §4.2.2, docs/model.md "Measurements and noise")."""
        n = self.n_stages
        return ops.concat([1.0 - z[:n], d[0], 1.0 - d[1], d[2], z[n], z[2 * n - 1]])

    def cost(self, z, u, ops):
        """(x_1 − 0.01)² + (x_n − 0.99)² + 0.001‖u − u⁰‖², per minute (paper eq. (control-obj))."""
        return self._stage_cost(z, u, self.u_nominal)

    def _stage_cost(self, z, u, u_ref):
        # One member (z (2n,), u_ref (2,)) or members as columns (z (2n, B), u_ref (2, 1)).
        return _equations.stage_cost(
            z[0],
            z[self.n_stages - 1],
            u,
            u_ref,
            self.x_bottom_ref,
            self.x_top_ref,
            self.input_weight,
        )

    # ------------------------------------------------------------------ members as columns
    # Members along the LAST axis: z (2n, B), u (2, B), d (3, B). The stage shifts of the balances
    # then move whole rows of B members and the policy's layers are plain matrix products (the
    # layout of the closed loop's joint batch solve; docs/training.md). Column b of every result
    # equals the single-member method applied to member b.
    def rhs_batch(self, z, u, d):
        """:meth:`rhs` of B members at once, one member per column (the same balances)."""
        B = self._check_batch(z, u, d)
        z, u, d = (jnp.asarray(a, dtype=jnp.float64) for a in (z, u, d))
        return _equations.column_rhs(
            self.params(batched=True), z, u, d, _equations.jax_batch_ops(B)
        )

    def stage_cost_batch(self, z, u):
        """:meth:`stage_cost` of B members at once, one member per column."""
        self._check_batch(z, u)
        return self._stage_cost(z, u, self.u_nominal[:, None])

    def measurements_batch(self, z, d):
        """:meth:`measurements` of B members at once, one member per column."""
        B = self._check_batch(z, None, d)
        z, d = jnp.asarray(z, jnp.float64), jnp.asarray(d, jnp.float64)
        return self.outputs(z, d, _equations.jax_batch_ops(B))

    # ------------------------------------------------------------------ physical checks
    def is_physical(self, z):
        """Finite, compositions in [0, 1], holdups > 0 (a JAX boolean)."""
        n = self.n_stages
        x, M = z[:n], z[n:]
        return jnp.all(jnp.isfinite(z)) & jnp.all((x >= 0.0) & (x <= 1.0)) & jnp.all(M > 0.0)

    def is_physical_steady_state(self, z, u, d):
        """:meth:`is_physical` and every flow non-negative: L_T, V, the tray liquids, D, B."""
        V, L_trays, D, B = _equations.column_flows(self.params(), z, u, d, _equations.JAX_OPS)
        flows_ok = jnp.all(V >= 0) & jnp.all(L_trays >= 0) & (D >= 0) & (B >= 0) & (u[0] >= 0)
        return self.is_physical(z) & flows_ok

    def check_state_values(self, z, what: str = "z") -> None:
        """Raise ValueError unless every state in ``z`` (..., 2n) is physical: finite,
        compositions x_i in [0, 1], holdups M_i > 0. Not checked (returns) if ``z`` is traced."""
        if not is_concrete(z):
            return
        n = self.n_stages
        arr = np.asarray(z, dtype=float).reshape(-1, 2 * n)
        bad = ~np.all(np.isfinite(arr), axis=1)
        if np.any(bad):
            raise ValueError(f"{what} must be finite; state {int(np.argmax(bad))} is not.")
        x, M = arr[:, :n], arr[:, n:]
        for values, bad, symbol, rule in (
            (x, (x < 0) | (x > 1), "x", "compositions x_1..x_n must lie in [0, 1]"),
            (M, M <= 0, "M", "holdups M_1..M_n must be > 0"),
        ):
            if np.any(bad):
                k, i = np.argwhere(bad)[0]
                raise ValueError(
                    f"{what}: {rule}; state {k} has {symbol}_{i + 1} = {float(values[k, i])!r}."
                )

    def check_parameters(self, params: dict) -> None:
        """Raise ValueError unless each concrete value in ``params`` (name -> array, any leading
        member axis) lies in the range the constructor accepts for it: α > 1, τ_L > 0, holdups
        M⁰ > 0, flows and gains ≥ 0, λ (and any other name) finite. Traced values are not
        checked."""
        for name, value in params.items():
            _check_scalar(name, value, **_PARAMETER_RANGES.get(name, {}))

    def physical_disturbance_range(self) -> tuple[np.ndarray, np.ndarray]:
        """F ≥ 0, 0 ≤ z_F ≤ 1, 0 ≤ q_F ≤ 1 (:data:`PHYSICAL_DISTURBANCE_RANGES`)."""
        lo, hi = zip(*PHYSICAL_DISTURBANCE_RANGES.values(), strict=True)
        return np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)

    def noise_std_bound(self) -> tuple[np.ndarray, np.ndarray]:
        """Truncated-normal noise per measurement (docs/model.md "Measurements and noise"):
        temperatures σ = 0.015, |η| ≤ 0.05; flows, q_F and holdups σ = 0.03, |η| ≤ 0.1."""
        is_T = np.array([k == "temperature" for k in self.measurement_kinds])
        return np.where(is_T, 0.015, 0.03), np.where(is_T, 0.05, 0.1)

    @property
    def measurement_kinds(self) -> tuple[str, ...]:
        """Kind of each candidate measurement: ``temperature``, ``flow``, ``fraction``,
        ``holdup``."""
        return ("temperature",) * self.n_stages + (
            "flow",
            "temperature",
            "fraction",
            "holdup",
            "holdup",
        )

    def policy_output_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The paper's output transform u = ½u_max(1 + σ) maps into (½u_max, u_max)."""
        u_max = np.asarray(self.u_max, dtype=float)
        return 0.5 * u_max, u_max

    # ------------------------------------------------------------------ conversions and states
    def temperatures(self, z: Float[Array, " 2n"]) -> Float[Array, " n"]:
        """Tray temperatures in K, T_i = x_i T_bL + (1 − x_i) T_bH."""
        x = jnp.asarray(z)[..., : self.n_stages]
        return x * self.T_bL + (1 - x) * self.T_bH

    def compositions_from_temperatures(self, T: Float[Array, "... n"]) -> Float[Array, "... n"]:
        """Inverse of :meth:`temperatures`: x_i = (T_bH − T_i) / (T_bH − T_bL)."""
        return (self.T_bH - jnp.asarray(T)) / (self.T_bH - self.T_bL)

    def equimolar_state(self, x0: float = 0.5) -> Float[Array, " 2n"]:
        """The start-up state (docs/model.md "Disturbance sequences"): x_i = x0, M_i = M⁰_i."""
        if is_concrete(x0) and not 0.0 <= float(x0) <= 1.0:
            raise ValueError(f"x0 is a mole fraction and must lie in [0, 1]; got {x0!r}.")
        return jnp.concatenate([jnp.full((self.n_stages,), x0), self.M0])

    def initial_state(self) -> Float[Array, " 2n"]:
        """Closed-loop runs start from the equimolar state."""
        return self.equimolar_state()

    def steady_state(self, u=None, d=None, **kwargs) -> Float[Array, " 2n"]:
        """:meth:`AbstractPlant.steady_state`, also refusing flows u = [L_T, V_B] that are not
        > 0."""
        if u is not None and is_concrete(u):
            ua = np.asarray(u, dtype=float)
            if ua.shape == (2,) and not np.all(np.isfinite(ua) & (ua > 0)):
                raise ValueError(f"steady_state: u = [L_T, V_B] must be finite and > 0; got {ua}.")
        return super().steady_state(u, d, **kwargs)


def _check_structure(n_stages, feed_stage) -> int:
    if not isinstance(n_stages, numbers.Integral) or isinstance(n_stages, bool):
        raise ValueError(f"n_stages must be an integer >= 3; got {n_stages!r}.")
    if n_stages < 3:
        raise ValueError(f"n_stages must be >= 3 (reboiler, one tray, condenser); got {n_stages}.")
    if not isinstance(feed_stage, numbers.Integral) or not 2 <= feed_stage <= n_stages - 1:
        raise ValueError(
            f"feed_stage must be an integer tray index in 2..{n_stages - 1} "
            f"(1 = reboiler, {n_stages} = condenser); got {feed_stage!r}."
        )
    return int(n_stages)


def _check_scalars(*, alpha, tau_L, lam, D_s, B_s, K_D, K_B, LT_nominal, VB_nominal, T_bL, T_bH):
    _check_scalar("alpha", alpha, low=1.0, low_open=True)
    _check_scalar("tau_L", tau_L, low=0.0, low_open=True)
    _check_scalar("lam", lam)
    for name, v in (("D_s", D_s), ("B_s", B_s), ("K_D", K_D), ("K_B", K_B)):
        _check_scalar(name, v, low=0.0)
    _check_scalar("LT_nominal", LT_nominal, low=0.0)
    _check_scalar("VB_nominal", VB_nominal, low=0.0)
    _check_scalar("T_bL", T_bL, low=0.0, low_open=True)
    _check_scalar("T_bH", T_bH, low=0.0, low_open=True)
    if is_concrete(T_bL) and is_concrete(T_bH) and not float(T_bH) > float(T_bL):
        raise ValueError(
            f"T_bH (heavy boiling point) must exceed T_bL; got T_bL={T_bL}, T_bH={T_bH}."
        )


def _default_L0(n: int, feed_stage: int, LT_nominal, d_nominal):
    # Nominal tray liquid flows: L_T + q_F F below and at the feed, L_T above it.
    tray = np.arange(2, n)
    if is_concrete(LT_nominal) and is_concrete(d_nominal):
        F0, qF0 = float(d_nominal[0]), float(d_nominal[2])
        return np.where(tray <= feed_stage, float(LT_nominal) + qF0 * F0, float(LT_nominal))
    return jnp.where(tray <= feed_stage, LT_nominal + d_nominal[2] * d_nominal[0], LT_nominal)


def _check_ranges(col: Column) -> None:
    """Bounds ordered, flows non-negative, disturbance ranges physical, nominal values inside."""
    for lo_name, hi_name, lo, hi in (
        ("u_min", "u_max", col.u_min, col.u_max),
        ("d_min", "d_max", col.d_min, col.d_max),
    ):
        if is_concrete(lo) and is_concrete(hi) and np.any(np.asarray(lo) > np.asarray(hi)):
            raise ValueError(f"{lo_name} must be <= {hi_name} entrywise; got {lo} and {hi}.")
    if is_concrete(col.u_min) and np.any(np.asarray(col.u_min) < 0):
        raise ValueError(f"u_min must be >= 0 (flows are non-negative); got {col.u_min}.")
    if is_concrete(col.d_min) and is_concrete(col.d_max):
        lo, hi = np.asarray(col.d_min), np.asarray(col.d_max)
        if lo[0] < 0 or lo[1] < 0 or hi[1] > 1 or lo[2] < 0 or hi[2] > 1:
            raise ValueError(
                "disturbance ranges must satisfy F >= 0, 0 <= z_F <= 1, 0 <= q_F <= 1; "
                f"got d_min={lo}, d_max={hi}."
            )
        if is_concrete(col.d_nominal):
            d0 = np.asarray(col.d_nominal)
            if np.any(d0 < lo) or np.any(d0 > hi):
                raise ValueError(
                    f"d_nominal must lie within [d_min, d_max] = [{lo.tolist()}, "
                    f"{hi.tolist()}] entrywise; got {d0.tolist()}."
                )
    if is_concrete(col.u_nominal) and is_concrete(col.u_min) and is_concrete(col.u_max):
        u0, lo, hi = (np.asarray(a) for a in (col.u_nominal, col.u_min, col.u_max))
        if np.any(u0 < lo) or np.any(u0 > hi):
            raise ValueError(
                f"the nominal inputs [LT_nominal, VB_nominal] = {u0.tolist()} must lie within "
                f"[u_min, u_max] = [{lo.tolist()}, {hi.tolist()}] entrywise."
            )


#: Physical range of each disturbance of the column: a feed flow is not negative, a mole fraction
#: and the feed liquid fraction lie in [0, 1].
PHYSICAL_DISTURBANCE_RANGES = {"F": (0.0, math.inf), "zF": (0.0, 1.0), "qF": (0.0, 1.0)}
