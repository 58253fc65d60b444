"""An exothermic CSTR: the second plant shipped with distil_jax (docs/plants.md).

The textbook jacketed continuous stirred-tank reactor with one irreversible, first-order,
exothermic reaction A → B and the cooling-jacket temperature as the manipulated input, with the
numbers of Seborg, Edgar, Mellichamp & Doyle, *Process Dynamics and Control* (the nonisothermal
CSTR of its modelling and nonlinear-control chapters; the same numbers are Hedengren's APMonitor
CSTR benchmark). Its default operating point C_A = 0.5 mol/L, T = 350 K, T_c = 300 K is the
middle of the reactor's three steady states: open-loop unstable (one eigenvalue ≈ +2.8 /min), so
the reactor needs feedback to stay there. Time in minutes.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float

from ._numerics import as_f64, is_concrete
from .plant import AbstractPlant

__all__ = ["CSTR"]


def _positive(name: str, value) -> None:
    if is_concrete(value) and not np.all(np.asarray(value, dtype=float) > 0):
        raise ValueError(f"CSTR parameter {name!r} must be > 0; got {value!r}.")


class CSTR(AbstractPlant):
    r"""Jacketed CSTR, reaction A → B, rate k₀ e^{−E/(RT)} C_A (Seborg et al.; module doc).

    .. math::

        \dot C_A = \tfrac{q}{V}(C_{Af} − C_A) − k(T) C_A,\qquad
        \dot T = \tfrac{q}{V}(T_f − T) + \tfrac{−ΔH}{ρ C_p} k(T) C_A
                 + \tfrac{UA}{V ρ C_p}(T_c − T)

    State ``z = [C_A, T]`` (mol/L, K); input ``u = [T_c]`` (K); disturbances
    ``d = [C_Af, T_f]`` (mol/L, K). Measurements ``[C_A, T̄, C_Af, T̄_f]`` with the normalised
    temperatures T̄ = (T − 350 K)/25 K the policy reads (like the column's T̄). Stage cost
    ``(C_A − C_A^sp)² + r (T_c − T_c⁰)²`` per minute, with T_c⁰ = ``u_nominal`` the steady-state
    jacket temperature at the set point and nominal disturbances.

    **Arguments** (keywords; units L, min, g, J, mol, K): ``q``, ``V``, ``rho``, ``Cp``, ``dH``
    (ΔH, < 0 for an exothermic reaction), ``E_R`` (E/R), ``k0``, ``UA``; ``CA_sp`` the set point;
    ``Tc_min``/``Tc_max`` the input bounds; ``d_nominal``, ``d_min``, ``d_max`` the disturbances;
    ``input_weight`` r.

    **Raises** ValueError for a parameter out of its range or a set point with no steady state
    (C_A^sp must lie in (0, C_Af⁰)) or whose T_c⁰ is not strictly inside the input bounds.
    """

    q: Float[Array, ""]
    V: Float[Array, ""]
    rho: Float[Array, ""]
    Cp: Float[Array, ""]
    dH: Float[Array, ""]
    E_R: Float[Array, ""]
    k0: Float[Array, ""]
    UA: Float[Array, ""]
    CA_sp: Float[Array, ""]
    input_weight: Float[Array, ""]
    u_nominal: Float[Array, " 1"]
    u_min: Float[Array, " 1"]
    u_max: Float[Array, " 1"]
    d_nominal: Float[Array, " 2"]
    d_min: Float[Array, " 2"]
    d_max: Float[Array, " 2"]

    state_names: ClassVar[tuple[str, ...]] = ("CA", "T")
    input_names: ClassVar[tuple[str, ...]] = ("Tc",)
    disturbance_names: ClassVar[tuple[str, ...]] = ("CAf", "Tf")
    measurement_names: ClassVar[tuple[str, ...]] = ("CA", "T", "CAf", "Tf")
    #: The normalisation of the measured temperatures, T̄ = (T − T_REF)/T_SPAN.
    T_REF: ClassVar[float] = 350.0
    T_SPAN: ClassVar[float] = 25.0

    def __init__(
        self,
        *,
        q=100.0,
        V=100.0,
        rho=1000.0,
        Cp=0.239,
        dH=-5.0e4,
        E_R=8750.0,
        k0=7.2e10,
        UA=5.0e4,
        CA_sp=0.5,
        Tc_min=280.0,
        Tc_max=320.0,
        d_nominal=(1.0, 350.0),
        d_min=(0.9, 340.0),
        d_max=(1.1, 360.0),
        input_weight=1e-5,
    ):
        for name, v in (("q", q), ("V", V), ("rho", rho), ("Cp", Cp), ("E_R", E_R), ("k0", k0)):
            _positive(name, v)
        for name, v in (("UA", UA), ("input_weight", input_weight)):
            if is_concrete(v) and not float(v) >= 0:
                raise ValueError(f"CSTR parameter {name!r} must be >= 0; got {v!r}.")
        self.q, self.V, self.rho, self.Cp = (
            as_f64(v, (), n) for v, n in ((q, "q"), (V, "V"), (rho, "rho"), (Cp, "Cp"))
        )
        self.dH, self.E_R, self.k0, self.UA = (
            as_f64(v, (), n) for v, n in ((dH, "dH"), (E_R, "E_R"), (k0, "k0"), (UA, "UA"))
        )
        self.CA_sp = as_f64(CA_sp, (), "CA_sp")
        self.input_weight = as_f64(input_weight, (), "input_weight")
        self.d_nominal = as_f64(d_nominal, (2,), "d_nominal")
        self.d_min = as_f64(d_min, (2,), "d_min")
        self.d_max = as_f64(d_max, (2,), "d_max")
        self.u_min = as_f64((Tc_min,), (1,), "Tc_min")
        self.u_max = as_f64((Tc_max,), (1,), "Tc_max")
        self.check_disturbance_values(jnp.stack([self.d_min, self.d_nominal, self.d_max]), "d")
        if is_concrete(self.d_min) and is_concrete(self.d_max):
            lo, d0, hi = (np.asarray(a) for a in (self.d_min, self.d_nominal, self.d_max))
            if np.any(d0 < lo) or np.any(d0 > hi):
                raise ValueError(
                    f"need d_min <= d_nominal <= d_max entrywise; got {lo}, {d0}, {hi}."
                )
        if is_concrete(self.CA_sp) and not 0 < float(self.CA_sp) < float(self.d_nominal[0]):
            raise ValueError(
                f"CA_sp must lie in (0, C_Af⁰) = (0, {float(self.d_nominal[0])}) mol/L for a "
                f"steady state to exist; got {float(self.CA_sp)}."
            )
        self.u_nominal = self.operating_point()[1]
        if is_concrete(self.u_nominal) and is_concrete(self.u_min) and is_concrete(self.u_max):
            u0, lo, hi = (float(np.asarray(a)[0]) for a in (self.u_nominal, self.u_min, self.u_max))
            if not lo < u0 < hi:
                raise ValueError(
                    f"the set point's jacket temperature T_c⁰ = {u0:.3f} K must lie strictly "
                    f"inside [Tc_min, Tc_max] = [{lo}, {hi}] K."
                )

    # ------------------------------------------------------------------ the model, written once
    def _rate(self, z, ops):
        # The reaction rate k(T) C_A in mol/(L min).
        return self.k0 * ops.exp(-self.E_R / z[1]) * z[0]

    def dynamics(self, z, u, d, ops):
        """[dC_A/dt, dT/dt]: the component and energy balances (class doc)."""
        r = self._rate(z, ops)
        dilution = self.q / self.V
        dCA = dilution * (d[0] - z[0]) - r
        dT = (
            dilution * (d[1] - z[1])
            + (-self.dH / (self.rho * self.Cp)) * r
            + self.UA / (self.V * self.rho * self.Cp) * (u[0] - z[1])
        )
        return ops.concat([dCA, dT])

    def outputs(self, z, d, ops):
        """``[C_A, T̄, C_Af, T̄_f]`` with T̄ = (T − 350 K)/25 K."""
        return ops.concat(
            [z[0], (z[1] - self.T_REF) / self.T_SPAN, d[0], (d[1] - self.T_REF) / self.T_SPAN]
        )

    def cost(self, z, u, ops):
        """(C_A − C_A^sp)² + r (T_c − T_c⁰)², in (mol/L)² per minute."""
        return (z[0] - self.CA_sp) ** 2 + self.input_weight * (u[0] - self.u_nominal[0]) ** 2

    # ------------------------------------------------------------------ operating point
    def operating_point(self, d: Float[Array, " 2"] | None = None):
        """The steady state at the set point C_A^sp and disturbances ``d`` (nominal if None),
        in closed form: k(T) = (q/V)(C_Af/C_A^sp − 1) gives T, the energy balance T_c.

        **Returns** ``(z, u)``: the state [C_A^sp, T] (2,) and the input [T_c] (1,).
        """
        d = self.d_nominal if d is None else jnp.asarray(d, jnp.float64)
        ca = self.CA_sp
        k = self.q / self.V * (d[0] / ca - 1.0)
        T = -self.E_R / jnp.log(k / self.k0)
        heat = self.q / self.V * (d[1] - T) + (-self.dH / (self.rho * self.Cp)) * k * ca
        Tc = T - heat / (self.UA / (self.V * self.rho * self.Cp))
        return jnp.stack([ca, T]), Tc[None]

    def initial_state(self) -> Float[Array, " 2"]:
        """The set-point steady state at nominal disturbances (:meth:`operating_point`)."""
        return self.operating_point()[0]

    def steady_state(self, u=None, d=None, *, z_guess=None, rtol=1e-10, atol=1e-12, **_):
        """The steady state nearest ``z_guess`` (default: the set point) by Newton's method.

        The reactor has up to three steady states for one (u, d); which one Newton's method
        finds depends on ``z_guess`` (no settling integration: the set point is unstable).

        **Raises** ValueError for bad concrete u, d or z_guess; an Equinox runtime error if
        Newton's method fails or ends at an unphysical state.
        """
        u = self.u_nominal if u is None else jnp.asarray(u, jnp.float64)
        d = self.d_nominal if d is None else jnp.asarray(d, jnp.float64)
        self._check_shapes(None, u, d)
        self.check_disturbance_values(d, "steady_state")
        z0 = self.initial_state() if z_guess is None else jnp.asarray(z_guess, jnp.float64)
        self._check_shapes(z0)
        self.check_state_values(z0, "z_guess")
        return _newton(self, z0, u, d, rtol, atol)

    # ------------------------------------------------------------------ checks and noise
    def is_physical(self, z) -> Bool[Array, ""]:
        """Finite, C_A ≥ 0 and T > 0 (a JAX boolean)."""
        return jnp.all(jnp.isfinite(z)) & (z[0] >= 0.0) & (z[1] > 0.0)

    def check_state_values(self, z, what: str = "z") -> None:
        """Raise ValueError unless every state [C_A, T] in the concrete ``z`` (..., 2) is finite
        with C_A ≥ 0 mol/L and T > 0 K; traced values are not checked."""
        if not is_concrete(z):
            return
        arr = np.asarray(z, dtype=float).reshape(-1, 2)
        ok = np.all(np.isfinite(arr), axis=1) & (arr[:, 0] >= 0) & (arr[:, 1] > 0)
        if not np.all(ok):
            k = int(np.argmin(ok))
            raise ValueError(
                f"{what}: state {k} = {arr[k].tolist()} is not physical (need finite C_A >= 0 "
                "mol/L and T > 0 K)."
            )

    def physical_disturbance_range(self) -> tuple[np.ndarray, np.ndarray]:
        """C_Af ≥ 0 mol/L and T_f ≥ 0 K."""
        return np.array([0.0, 0.0]), np.array([np.inf, np.inf])

    def noise_std_bound(self) -> tuple[np.ndarray, np.ndarray]:
        """Truncated-normal noise: concentrations σ = 0.005 mol/L (|η| ≤ 0.015), temperatures
        σ = 0.5 K (|η| ≤ 1.5 K), in the measured units (T̄: divided by 25 K)."""
        std = np.array([0.005, 0.5 / self.T_SPAN, 0.005, 0.5 / self.T_SPAN])
        return std, 3.0 * std


@eqx.filter_jit
def _newton(plant: CSTR, z0, u, d, rtol, atol):
    root = optx.root_find(
        lambda z, _: plant.rhs(z, u, d), optx.Newton(rtol=rtol, atol=atol), z0, throw=False
    )
    z = root.value
    residual = jnp.max(jnp.abs(plant.rhs(z, u, d)))
    bad = (root.result != optx.RESULTS.successful) | ~(residual <= 1e-8) | ~plant.is_physical(z)
    return eqx.error_if(
        z,
        bad,
        "steady_state: Newton's method found no physical steady state near z_guess (residual "
        "> 1e-8 or unphysical); try another z_guess.",
    )
