"""The plant interface: a process the closed loop, the training and the NMPC can all use.

A plant is an Equinox Module ``dz/dt = f(z, u, d)`` with measurements ``y = h(z, d)`` and a stage
cost ``l(z, u)``. A user defines one by subclassing :class:`AbstractPlant` and writing the three
functions **once**, over an array namespace ``ops`` (see :mod:`distil_jax._equations`:
``ops.concat``, ``ops.const``, ``ops.zeros``, ``ops.exp``, ``ops.log``, ``ops.sqrt`` besides
arithmetic and slicing). The JAX simulator calls them with ``jax.numpy`` operations and the CasADi
NMPC (:mod:`distil_jax.nmpc`) with CasADi's, so both use the very same model. ``docs/plants.md``
and ``notebooks/04_own_plant.ipynb`` walk through an example; :class:`~distil_jax.Column` (the
paper's column) and :class:`~distil_jax.CSTR` are the two plants shipped.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float

from . import _equations
from ._numerics import is_concrete

__all__ = ["AbstractPlant"]


class AbstractPlant(eqx.Module):
    """A process model ``dz/dt = f(z, u, d)``, ``y = h(z, d)``, cost ``l(z, u)`` (time in the
    plant's unit, minutes for the shipped plants).

    A concrete plant provides:

    * the names ``state_names``, ``input_names``, ``disturbance_names``, ``measurement_names``
      (tuples of strings; fields or properties);
    * ``u_nominal``, ``u_min``, ``u_max`` (n_u,) and ``d_nominal``, ``d_min``, ``d_max`` (n_d,):
      the nominal inputs and their bounds, the nominal disturbances and the range they vary in;
    * ``dynamics(z, u, d, ops)``, ``outputs(z, d, ops)`` and ``cost(z, u, ops)``: the model,
      written once over the namespace ``ops``. Keep them to arithmetic, slicing and ``ops``
      calls: they are evaluated on JAX arrays (one member or members as columns, ``(k, B)``)
      and on CasADi symbols.

    Optional overrides: :meth:`initial_state` (default: the nominal steady state),
    :meth:`check_state_values` and :meth:`is_physical` (default: finite), :meth:`noise_std_bound`
    (default: no noise), :meth:`policy_output_bounds` (default: ``[u_min, u_max]``) and the batch
    forms (default: ``jax.vmap`` over members).
    """

    state_names: eqx.AbstractVar[tuple[str, ...]]
    input_names: eqx.AbstractVar[tuple[str, ...]]
    disturbance_names: eqx.AbstractVar[tuple[str, ...]]
    measurement_names: eqx.AbstractVar[tuple[str, ...]]
    u_nominal: eqx.AbstractVar[Float[Array, " nu"]]
    u_min: eqx.AbstractVar[Float[Array, " nu"]]
    u_max: eqx.AbstractVar[Float[Array, " nu"]]
    d_nominal: eqx.AbstractVar[Float[Array, " nd"]]
    d_min: eqx.AbstractVar[Float[Array, " nd"]]
    d_max: eqx.AbstractVar[Float[Array, " nd"]]

    # ------------------------------------------------------------------ the model, written once
    @abc.abstractmethod
    def dynamics(self, z: Any, u: Any, d: Any, ops: _equations.ArrayOps) -> Any:
        """dz/dt at state ``z``, inputs ``u``, disturbances ``d`` in the namespace ``ops``."""

    @abc.abstractmethod
    def outputs(self, z: Any, d: Any, ops: _equations.ArrayOps) -> Any:
        """The noise-free candidate measurements, in ``measurement_names`` order."""

    @abc.abstractmethod
    def cost(self, z: Any, u: Any, ops: _equations.ArrayOps) -> Any:
        """The stage cost l(z, u) of the closed-loop objective ∫ l dt."""

    # ------------------------------------------------------------------ sizes
    @property
    def n_states(self) -> int:
        return len(self.state_names)

    @property
    def n_inputs(self) -> int:
        return len(self.input_names)

    @property
    def n_disturbances(self) -> int:
        return len(self.disturbance_names)

    @property
    def n_measurements(self) -> int:
        return len(self.measurement_names)

    # ------------------------------------------------------------------ one member (JAX)
    def _check_shapes(self, z=None, u=None, d=None) -> None:
        for name, v, names in (
            ("z", z, self.state_names),
            ("u", u, self.input_names),
            ("d", d, self.disturbance_names),
        ):
            if v is not None and jnp.shape(v) != (len(names),):
                raise ValueError(
                    f"{name} must have shape ({len(names)},) = [{', '.join(names)}]; got shape "
                    f"{jnp.shape(v)}. Use jax.vmap or the *_batch methods for batches."
                )

    def rhs(self, z: Float[Array, " nz"], u: Float[Array, " nu"], d: Float[Array, " nd"]):
        """dz/dt at (z, u, d) as a float64 JAX array (:meth:`dynamics`)."""
        self._check_shapes(z, u, d)
        z, u, d = (jnp.asarray(a, dtype=jnp.float64) for a in (z, u, d))
        return self.dynamics(z, u, d, _equations.JAX_OPS)

    def measurements(self, z: Float[Array, " nz"], d: Float[Array, " nd"]):
        """The noise-free candidate measurements y = h(z, d) (:meth:`outputs`)."""
        self._check_shapes(z, None, d)
        z, d = (jnp.asarray(a, dtype=jnp.float64) for a in (z, d))
        return self.outputs(z, d, _equations.JAX_OPS)

    def stage_cost(self, z: Float[Array, " nz"], u: Float[Array, " nu"]) -> Float[Array, ""]:
        """The stage cost l(z, u) (:meth:`cost`)."""
        self._check_shapes(z, u)
        z, u = (jnp.asarray(a, dtype=jnp.float64) for a in (z, u))
        return self.cost(z, u, _equations.JAX_OPS)

    # ------------------------------------------------------------------ members as columns
    def _check_batch(self, z, u=None, d=None) -> int:
        B = jnp.shape(z)[-1] if jnp.ndim(z) == 2 else -1
        for name, v, size in (
            ("z", z, self.n_states),
            ("u", u, self.n_inputs),
            ("d", d, self.n_disturbances),
        ):
            if v is not None and jnp.shape(v) != (size, B):
                raise ValueError(
                    f"{name} must have shape ({size}, B), one column per member, with the same "
                    f"B >= 1 for z, u and d; got shape {jnp.shape(v)}."
                )
        if B < 1:
            raise ValueError(
                f"z must have shape ({self.n_states}, B) with B >= 1; got {jnp.shape(z)}."
            )
        return B

    def rhs_batch(self, z: Float[Array, "nz B"], u: Float[Array, "nu B"], d: Float[Array, "nd B"]):
        """:meth:`rhs` of B members at once, one member per column (default: ``jax.vmap``)."""
        self._check_batch(z, u, d)
        return jax.vmap(self.rhs, in_axes=1, out_axes=1)(z, u, d)

    def measurements_batch(self, z: Float[Array, "nz B"], d: Float[Array, "nd B"]):
        """:meth:`measurements` of B members at once, one member per column."""
        self._check_batch(z, None, d)
        return jax.vmap(self.measurements, in_axes=1, out_axes=1)(z, d)

    def stage_cost_batch(self, z: Float[Array, "nz B"], u: Float[Array, "nu B"]):
        """:meth:`stage_cost` of B members at once, one member per column."""
        self._check_batch(z, u)
        return jax.vmap(self.stage_cost, in_axes=1)(z, u)

    # ------------------------------------------------------------------ optional hooks
    def initial_state(self) -> Float[Array, " nz"]:
        """The state a closed-loop run starts from by default (here: the nominal steady state)."""
        return self.steady_state()

    def is_physical(self, z: Float[Array, " nz"]) -> Bool[Array, ""]:
        """Whether ``z`` is a physical state, as a JAX boolean (here: finite)."""
        return jnp.all(jnp.isfinite(z))

    def is_physical_steady_state(self, z, u, d) -> Bool[Array, ""]:
        """Whether ``z`` is a physical steady state at (u, d) (here: :meth:`is_physical`; the
        column also requires non-negative internal and product flows)."""
        return self.is_physical(z)

    def check_state_values(self, z, what: str = "z") -> None:
        """Raise ValueError unless every state in the concrete ``z`` (..., n_z) is physical
        (:meth:`is_physical`); traced values are not checked."""
        if not is_concrete(z):
            return
        arr = np.asarray(z, dtype=float).reshape(-1, self.n_states)
        ok = np.asarray(jax.vmap(self.is_physical)(jnp.asarray(arr)))
        if not np.all(ok):
            k = int(np.argmin(ok))
            raise ValueError(f"{what}: state {k} is not physical: {arr[k].tolist()}.")

    @property
    def parameter_names(self) -> tuple[str, ...]:
        """The array fields a plant–model mismatch may change (:class:`~distil_jax.Mismatch`;
        here every array field but the nominal inputs, disturbances and their bounds)."""
        fixed = {"u_nominal", "u_min", "u_max", "d_nominal", "d_min", "d_max"}
        return tuple(
            f.name
            for f in dataclasses.fields(self)
            if f.name not in fixed and eqx.is_inexact_array(getattr(self, f.name, None))
        )

    def check_parameters(self, params: dict) -> None:
        """Raise ValueError unless every concrete value of ``params`` (name -> array, with any
        leading member axis) is a valid value of that parameter (here: finite); traced values
        are not checked."""
        for name, value in params.items():
            if is_concrete(value) and not np.all(np.isfinite(np.asarray(value, dtype=float))):
                raise ValueError(f"plant parameter {name!r} must be finite; got {value!r}.")

    def physical_disturbance_range(self) -> tuple[np.ndarray, np.ndarray]:
        """The physical range of each disturbance (low, high) as NumPy arrays: any value a
        sequence may hold, wider than the operating range [d_min, d_max] (here: unbounded)."""
        nd = self.n_disturbances
        return np.full(nd, -np.inf), np.full(nd, np.inf)

    def check_disturbance_values(self, values, what: str = "disturbances") -> None:
        """Raise ValueError unless every row of the concrete ``values`` (..., n_d) is finite and
        within :meth:`physical_disturbance_range`; traced values are not checked."""
        if not is_concrete(values):
            return
        v = np.asarray(values, dtype=float).reshape(-1, self.n_disturbances)
        lo, hi = self.physical_disturbance_range()
        bad = ~(np.isfinite(v) & (v >= lo) & (v <= hi))
        if np.any(bad):
            k, j = np.argwhere(bad.T)[0][::-1]  # the first bad disturbance, then its first row
            a, b = float(lo[j]), float(hi[j])
            rng = "" if a == -np.inf and b == np.inf else f" and in its physical range [{a}, {b}]"
            raise ValueError(
                f"{what}: {self.disturbance_names[j]} = {float(v[k, j])!r} (row {k}) must be "
                f"finite{rng} (d = [{', '.join(self.disturbance_names)}])."
            )

    def noise_std_bound(self) -> tuple[np.ndarray, np.ndarray]:
        """Default measurement noise: standard deviation and truncation bound per measurement,
        as NumPy arrays (here: none)."""
        m = self.n_measurements
        return np.zeros(m), np.zeros(m)

    def policy_output_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The open box a bounded policy maps into (:class:`~distil_jax.MLPPolicy`'s sigmoid
        output): by default ``(u_min, u_max)``."""
        return np.asarray(self.u_min, dtype=float), np.asarray(self.u_max, dtype=float)

    # ------------------------------------------------------------------ steady state
    def steady_state(
        self,
        u: Float[Array, " nu"] | None = None,
        d: Float[Array, " nd"] | None = None,
        *,
        z_guess: Float[Array, " nz"] | None = None,
        rtol: float = 1e-10,
        atol: float = 1e-12,
        t_settle: float = 5000.0,
    ) -> Float[Array, " nz"]:
        """The steady state z with rhs(z, u, d) = 0 (nominal u and d unless given).

        The plant is integrated from ``z_guess`` (default :meth:`initial_state`, the equimolar
        state for the column) over ``t_settle`` with diffrax's implicit ``Kvaerno5``, then polished
        with optimistix's Newton method. Works under ``jax.jit``/``jax.vmap``.

        **Raises** ValueError for bad concrete u or d; an Equinox runtime error if the
        integration or Newton's method fails, the residual ‖rhs‖∞ exceeds 1e-8 or the result is
        not physical (:meth:`is_physical`).
        """
        u = self.u_nominal if u is None else jnp.asarray(u, dtype=jnp.float64)
        d = self.d_nominal if d is None else jnp.asarray(d, dtype=jnp.float64)
        self._check_shapes(None, u, d)
        self.check_disturbance_values(d, "steady_state")
        if is_concrete(u) and not np.all(np.isfinite(np.asarray(u))):
            raise ValueError(f"steady_state: u must be finite; got {np.asarray(u)}.")
        if z_guess is None:
            # The default initial_state is this steady state itself: it cannot be the start.
            if type(self).initial_state is AbstractPlant.initial_state:
                raise ValueError(
                    f"{type(self).__name__}.steady_state needs z_guess, or the plant must "
                    "define initial_state()."
                )
            z_guess = self.initial_state()
        z0 = jnp.asarray(z_guess, jnp.float64)
        self._check_shapes(z0)
        return _steady_state(self, z0, u, d, rtol, atol, float(t_settle))


@eqx.filter_jit
def _steady_state(plant: AbstractPlant, z0, u, d, rtol, atol, t_settle):
    import diffrax

    term = diffrax.ODETerm(lambda t, z, args: plant.rhs(z, u, d))
    sol = diffrax.diffeqsolve(
        term,
        diffrax.Kvaerno5(),
        t0=0.0,
        t1=t_settle,
        dt0=0.01,
        y0=z0,
        stepsize_controller=diffrax.PIDController(rtol=1e-8, atol=1e-10),
        max_steps=20_000,
        throw=False,
    )
    z_int = eqx.error_if(
        sol.ys[-1],
        sol.result != diffrax.RESULTS.successful,
        f"steady_state: integration towards the steady state failed (diffrax did not reach "
        f"t={t_settle:g}); check the inputs/disturbances or pass z_guess.",
    )
    newton = optx.Newton(rtol=rtol, atol=atol)
    root = optx.root_find(
        lambda z, _: plant.rhs(z, u, d), newton, z_int, max_steps=100, throw=False
    )
    z = root.value
    residual = jnp.max(jnp.abs(plant.rhs(z, u, d)))
    physical = plant.is_physical_steady_state(z, u, d)
    bad = (root.result != optx.RESULTS.successful) | ~(residual <= 1e-8) | ~physical
    return eqx.error_if(
        z,
        bad,
        "steady_state: no physical steady state found (Newton's method did not converge to "
        "residual <= 1e-8 at a physical state, is_physical_steady_state). The inputs/"
        "disturbances may admit none.",
    )
