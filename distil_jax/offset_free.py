"""The offset-free output-feedback policy κ_of: learned controlled variables with integral action.

The paper's policies are static, so under model mismatch none is offset-free (paper §7,
"Further work"). :class:`OffsetFreePolicy` adds n_u integrators c whose rate depends on the
measurements only::

    g(ζ)  = G (ζ − r) + g₀                                   the learned controlled variables
    dc/dt = g(ζ) − k_aw · (I + P) w(c)                      clamped integrators (back-calculation)
    h     = σ(W0 [H ∘ ζ; c] + b0)
    u     = low + (high − low) · σ(W1 h + b1 + K c)

with ζ the selected measurements (noise included), r a fixed reference (by default their nominal
steady-state values). At any closed-loop steady state with |c| < c_max the rate is g(ζ) = 0
exactly, whatever the plant–model mismatch: the n_u combinations g are held at zero by structure,
and training (over mismatch and the held measurement bias) chooses which combinations.

When an input saturates and its integrator is clamped, the coupling P (off-diagonal, learned;
zero to start) passes the clamped integrator's unmet rate to the others: at such a steady state
integrator j holds g_j = P_ji g_i instead of g_j = 0, a compromise between the two controlled
variables (the constrained optimum's, not one variable at any price). With no integrator clamped
w = 0 and P plays no part.

The clamp w (:func:`clamp_excess`) is zero inside the box |c| ≤ c_max and grows like the excess
|c| − c_max outside it (quadratically over its first δ = c_max/10, so it is C¹), with slope at
most 1: the anti-windup pulls c back at most at rate k_aw per minute, a bounded stiffness the
online forms' one RK4 step per sample handles (k_aw·dt < 2.7). Without coupling |c_i| never
exceeds max(|c_i(0)|, c_max + δ + sup|g_i| / k_aw); a coupling adds its term to g_i's. The
design and the alternatives considered: docs/offset_free.md.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from . import _numerics  # noqa: F401  (float64)
from .measurements import MeasurementSelection
from .plant import AbstractPlant
from .policy import (
    AbstractStatefulPolicy,
    MLPPolicy,
    _bounded,
    _check_measurements,
    _selected,
    _two_layers,
    sigmoid,
)

__all__ = ["OffsetFreePolicy", "default_names", "offset_free_from_static", "offset_free_start"]


def clamp_excess(c, c_max: float, fmax=jnp.maximum, fmin=jnp.minimum):
    """w(c): zero for |c| ≤ c_max, odd in c; with e = |c| − c_max > 0 it is e²/(2δ) for e < δ
    and e − δ/2 beyond, δ = c_max/10 (C¹, slope in [0, 1]). ``fmax``, ``fmin``: the array
    namespace's (NumPy's or CasADi's for the online forms)."""
    delta = 0.1 * c_max

    def one_side(e):
        e = fmax(e, 0.0)
        q = fmin(e, delta)
        return q * q / (2.0 * delta) + (e - q)

    return one_side(c - c_max) - one_side(-c - c_max)


class OffsetFreePolicy(AbstractStatefulPolicy):
    """κ_of: a sigmoid network with n_u clamped integrators of learned controlled variables.

    Equations in the module doc. The trained parameters are the network's (H, W0, b0, W1, b1),
    the integral path K (n_u, n_u), the controlled variables (G, g₀) and the coupling P; the
    reference r, the clamp c_max and its gain k_aw are static.

    **Arguments:** ``plant``, ``key``, ``names``, ``width``, ``output_bias`` as for
    :class:`~distil_jax.MLPPolicy`, and

    - ``reference``: r, the selected measurements' values at the linearisation point (k,);
      default ``plant.measurements(plant.steady_state(), plant.d_nominal)``.
    - ``controlled``: one ``(name, gain)`` per input, in input order: integrator i starts as
      dc_i/dt = gain · (y_name − setpoint_i). Default: G = g₀ = 0 (the integrators at rest until
      trained).
    - ``setpoints``: the values the ``controlled`` measurements are driven to (default: their
      reference values).
    - ``integral_range``: K starts as ``integral_range / c_max`` · I, so the integrators can
      shift each output's pre-activation by ± ``integral_range``.
    - ``coupling``: P (n_u, n_u; its diagonal is not used), default zero.
    - ``c_max``, ``anti_windup``: the clamp's box and gain k_aw (per minute).

    At c = 0 the network's c-inputs start at zero weight, so an untrained policy is the static
    network until its integrators move (near nominal, where g ≈ 0, they barely do).

    **Raises** ValueError for a bad size, name, gain or bound.
    """

    selection: MeasurementSelection
    H: Float[Array, " k"]
    W0: Float[Array, "w k+nu"]
    b0: Float[Array, " w"]
    W1: Float[Array, "nu w"]
    b1: Float[Array, " nu"]
    K: Float[Array, "nu nu"]
    G: Float[Array, "nu k"]
    g0: Float[Array, " nu"]
    P: Float[Array, "nu nu"]
    reference: tuple[float, ...] = eqx.field(static=True)
    c_max: float = eqx.field(static=True)
    anti_windup: float = eqx.field(static=True)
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
        *,
        reference: Sequence[float] | None = None,
        controlled: Sequence[tuple[str, float]] | None = None,
        setpoints: Sequence[float] | None = None,
        coupling=None,
        integral_range: float = 4.0,
        c_max: float = 1.0,
        anti_windup: float = 2.0,
    ):
        nu = plant.n_inputs
        layers = _two_layers(plant, jax.random.split(key), names, width, nu, output_bias)
        for name, value in layers.items():
            setattr(self, name, value)
        k = len(self.selection)
        self.W0 = self.W0.at[:, k:].set(0.0)
        self.c_max = _positive(c_max, "c_max")
        self.anti_windup = _positive(anti_windup, "anti_windup")
        self.K = _positive(integral_range, "integral_range") / self.c_max * jnp.eye(nu)
        self.reference = _reference(plant, self.selection, reference)
        self.G, self.g0 = _controlled(self.selection, self.reference, nu, controlled, setpoints)
        self.P = jnp.zeros((nu, nu)) if coupling is None else jnp.asarray(coupling, jnp.float64)
        if self.P.shape != (nu, nu):
            raise ValueError(f"coupling must have shape ({nu}, {nu}); got {self.P.shape}.")

    @property
    def n_controller_states(self) -> int:
        return len(self.u_low)

    @property
    def width(self) -> int:
        return self.W0.shape[0]

    def controlled_variables(self, y: Float[Array, " m"]) -> Float[Array, " nu"]:
        """g(ζ) (n_u,), or (n_u, B) for members as columns: zero at an unclamped steady state."""
        _check_measurements(y, self.n_candidates, batch=jnp.ndim(y) == 2)
        ys = jnp.asarray(y)
        col = lambda v: jnp.reshape(v, jnp.shape(v) + (1,) * (ys.ndim - 1))
        zeta = _selected(self.selection, ys)
        return self.G @ (zeta - col(jnp.asarray(self.reference))) + col(self.g0)

    def output(self, y, c):
        _check_measurements(y, self.n_candidates, batch=jnp.ndim(y) == 2)
        ys, cs = jnp.asarray(y), jnp.asarray(c)
        col = lambda v: jnp.reshape(v, jnp.shape(v) + (1,) * (ys.ndim - 1))
        zeta = col(self.H) * _selected(self.selection, ys)
        h = sigmoid(self.W0 @ jnp.concatenate([zeta, cs]) + col(self.b0))
        return _bounded(self.u_low, self.u_high, self.W1 @ h + col(self.b1) + self.K @ cs)

    def anti_windup_matrix(self) -> Float[Array, "nu nu"]:
        """k_aw (I + P) with P's diagonal removed: dc/dt = g(ζ) − this @ w(c)."""
        eye = jnp.eye(self.P.shape[0])
        return self.anti_windup * (eye + self.P * (1.0 - eye))

    def state_rhs(self, y, c):
        excess = clamp_excess(jnp.asarray(c), self.c_max)
        return self.controlled_variables(y) - self.anti_windup_matrix() @ excess

    # The formulas broadcast along a trailing member axis: the batch forms are the same code.
    def output_batch(self, ys, cs):
        return self.output(ys, cs)

    def state_rhs_batch(self, ys, cs):
        return self.state_rhs(ys, cs)


def offset_free_from_static(
    static: MLPPolicy, plant: AbstractPlant, names: Sequence[str] | None = None, **kwargs
) -> OffsetFreePolicy:
    """An :class:`OffsetFreePolicy` whose network is the trained static ``static``.

    ``names`` (default: the static policy's) must include every measurement ``static`` reads;
    the network's weights on the others and on c start at zero, so at c = 0 the result computes
    exactly what ``static`` does. ``kwargs`` go to :class:`OffsetFreePolicy` (``controlled``,
    ``reference``, ...).

    **Raises** ValueError if ``names`` misses one of the static policy's measurements.
    """
    names = tuple(static.measurement_names if names is None else names)
    missing = [n for n in static.measurement_names if n not in names]
    if missing:
        raise ValueError(f"names must include the static policy's measurements; missing {missing}.")
    policy = OffsetFreePolicy(plant, jax.random.PRNGKey(0), names, static.width, **kwargs)
    cols = np.asarray([names.index(n) for n in static.measurement_names])
    H = policy.H.at[cols].set(static.H)
    W0 = jnp.zeros_like(policy.W0).at[:, cols].set(static.W0)
    return eqx.tree_at(
        lambda p: (p.H, p.W0, p.b0, p.W1, p.b1), policy, (H, W0, static.b0, static.W1, static.b1)
    )


def default_names(column) -> tuple[str, ...]:
    """κ_of's measurements on the column: every tray temperature and F, T_F, q_F."""
    return (*(f"T{i}" for i in range(1, column.n_stages + 1)), "F", "TF", "qF")


def offset_free_start(
    static: MLPPolicy,
    column,
    names: Sequence[str] | None = None,
    *,
    cvs: str = "pair",
    gain: float = 4.0,
    coupling: bool = True,
    **kwargs,
) -> OffsetFreePolicy:
    """κ_of for the column, started from the trained static ``static`` (docs/offset_free.md,
    "A short training and what it reached").

    ``names``: the measurements κ_of reads (default: every temperature and F, T_F, q_F).
    ``cvs``: the integrators' starting controlled variables:

    - ``"pair"``: L_T's integrator integrates gain · (T̄_{n−4} − r), V_B's −gain · (T̄5 − r),
      each temperature towards its nominal value (the start chosen on the validation sequence);
    - ``"local"``: the exact local method's: H Δζ ≈ Δ[x_n, x_1], the combination of the
      measurements minimising the steady-state error of that estimate caused by the disturbances
      over their ranges and by the held noise (its σ), linearised at the nominal steady state;
      then g = gain · [x_n^ref − x̂_n, x̂_1 − x_1^ref].

    With ``coupling``, P starts at the locally optimal compromise for one saturated input
    (:func:`_saturation_coupling`). ``kwargs`` go to :func:`offset_free_from_static`.

    **Raises** TypeError if ``column`` is not a :class:`~distil_jax.Column`; ValueError for an
    unknown ``cvs`` or as :func:`offset_free_from_static`.
    """
    from .column import Column

    if not isinstance(column, Column):
        raise TypeError(f"offset_free_start needs a Column; got {type(column).__name__}.")
    if cvs not in ("pair", "local"):
        raise ValueError(f"cvs must be 'pair' or 'local'; got {cvs!r}.")
    gain = _positive(gain, "gain")
    n = column.n_stages
    names = default_names(column) if names is None else names
    if cvs == "pair":
        controlled = [(f"T{n - 4}", gain), ("T5", -gain)]
        policy = offset_free_from_static(static, column, names, controlled=controlled, **kwargs)
    else:
        policy = offset_free_from_static(static, column, names, **kwargs)
    sens = _sensitivities(column, np.asarray(policy.selection.indices))
    if cvs == "local":
        G, g0 = _local_controlled_variables(column, policy, sens, gain)
        policy = eqx.tree_at(lambda p: (p.G, p.g0), policy, (jnp.asarray(G), jnp.asarray(g0)))
    if coupling:
        P = _saturation_coupling(policy, sens)
        policy = eqx.tree_at(lambda p: p.P, policy, jnp.asarray(P))
    return policy


def _sensitivities(column, idx):
    """Steady-state gains by central differences at the nominal point: of the measurements
    ``idx`` and of x = [x_n, x_1] with respect to u and d; and their nominal values."""
    n = column.n_stages
    u0, d0 = np.asarray(column.u_nominal), np.asarray(column.d_nominal)
    d_hi = np.asarray(column.d_max)

    def ss(u, d):
        z = column.steady_state(jnp.asarray(u), jnp.asarray(d))
        y = np.asarray(column.measurements(z, jnp.asarray(d)))[idx]
        return y, np.asarray([z[n - 1], z[0]])

    def gains(which, base, h):
        cols_y, cols_x = [], []
        for j in range(base.size):
            e = np.zeros(base.size)
            e[j] = h
            # A disturbance at its upper bound (q_F's nominal 1): a backward difference.
            one_sided = which == "d" and d0[j] + h > d_hi[j]
            if which == "u":
                up, dn = ss(u0 + e, d0), ss(u0 - e, d0)
            else:
                up, dn = ss(u0, d0 + (0 if one_sided else e)), ss(u0, d0 - e)
            step = h if one_sided else 2 * h
            cols_y.append((up[0] - dn[0]) / step)
            cols_x.append((up[1] - dn[1]) / step)
        return np.stack(cols_y, 1), np.stack(cols_x, 1)

    Gy, Gx = gains("u", u0, 1e-3)
    Gyd, Gxd = gains("d", d0, 1e-3)
    return Gy, Gx, Gyd, Gxd, ss(u0, d0)


def _local_controlled_variables(column, policy, sens, gain: float):
    """G, g₀ of the exact local method (self-optimising control; see :func:`offset_free_start`)."""
    Gy, Gx, Gyd, Gxd, (y_nom, x_nom) = sens
    idx = np.asarray(policy.selection.indices)
    F = Gyd - Gy @ np.linalg.solve(Gx, Gxd)  # the optimal measurement change per unit d
    Wd = np.diag(0.5 * (np.asarray(column.d_max) - np.asarray(column.d_min)))
    std, _ = column.noise_std_bound()
    Y = np.concatenate([F @ Wd, np.diag(np.asarray(std)[idx])], axis=1)
    H0 = np.linalg.solve(Y @ Y.T, Gy).T  # (n_u, k)
    H = Gx @ np.linalg.solve(H0 @ Gy, H0)  # H Gy = Gx: H Δζ estimates Δx
    D = gain * np.diag([-1.0, 1.0])
    x_ref = np.array([float(column.x_top_ref), float(column.x_bottom_ref)])
    r = np.asarray(policy.reference)
    G = D @ H  # g = D (H (ζ − y_nom) + x_nom − x_ref), written as G (ζ − r) + g₀
    g0 = D @ (H @ (r - y_nom) + x_nom - x_ref)
    return G, g0


def _saturation_coupling(policy, sens):
    """P such that, with input i saturated and its integrator clamped, integrator j's condition
    g_j = P_ji g_i is locally the constrained optimum of the compositions' squared errors: the
    error orthogonal to the compositions' response to input j."""
    Gy, Gx, *_ = sens
    T = np.asarray(policy.G) @ Gy @ np.linalg.inv(Gx)  # g ≈ T e near nominal
    nu = T.shape[0]
    if nu != 2:
        raise ValueError(f"the saturation coupling is defined for two inputs; got {nu}.")
    P = np.zeros((2, 2))
    for j, i in ((0, 1), (1, 0)):  # T[j] − P_ji T[i] = λ Gx[:, j]ᵀ, solved for (P_ji, λ)
        P[j, i] = np.linalg.solve(np.stack([T[i], Gx[:, j]], axis=1), T[j])[0]
    return P


def _positive(x, what: str) -> float:
    if not isinstance(x, numbers.Real) or isinstance(x, bool) or not (np.isfinite(x) and x > 0):
        raise ValueError(f"{what} must be a finite number > 0; got {x!r}.")
    return float(x)


def _reference(plant, selection, reference) -> tuple[float, ...]:
    if reference is None:
        y = plant.measurements(plant.steady_state(), plant.d_nominal)
        reference = np.asarray(y)[np.asarray(selection.indices)]
    r = np.asarray(reference, dtype=float)
    if r.shape != (len(selection),) or not np.all(np.isfinite(r)):
        raise ValueError(
            f"reference must be {len(selection)} finite values (one per selected measurement); "
            f"got shape {r.shape}."
        )
    return tuple(float(v) for v in r)


def _controlled(selection, reference, nu: int, controlled, setpoints):
    """G and g₀ so that integrator i integrates gain_i · (y_{name_i} − setpoint_i)."""
    G, g0 = np.zeros((nu, len(selection))), np.zeros(nu)
    if controlled is None:
        if setpoints is not None:
            raise ValueError("setpoints need controlled=[(name, gain), ...].")
        return jnp.asarray(G), jnp.asarray(g0)
    controlled = list(controlled)
    if len(controlled) != nu:
        raise ValueError(f"controlled needs one (name, gain) per input ({nu}); got {controlled}.")
    s = None if setpoints is None else np.asarray(setpoints, dtype=float)
    if s is not None and s.shape != (nu,):
        raise ValueError(f"setpoints needs one value per input ({nu}); got shape {s.shape}.")
    for i, (name, gain) in enumerate(controlled):
        if name not in selection.names:
            raise ValueError(f"controlled measurement {name!r} is not among {selection.names}.")
        if not isinstance(gain, numbers.Real) or not np.isfinite(gain):
            raise ValueError(f"the gain of {name!r} must be a finite number; got {gain!r}.")
        j = selection.names.index(name)
        G[i, j] = gain
        g0[i] = 0.0 if s is None else gain * (reference[j] - s[i])
    return jnp.asarray(G), jnp.asarray(g0)
