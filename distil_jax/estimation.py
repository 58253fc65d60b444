"""State estimation for output-feedback NMPC: a continuous–discrete extended Kalman filter for any
plant, its offset-free form, and the estimator + NMPC controller (docs/estimation.md).

The filter (:class:`ExtendedKalmanFilter`) holds its settings; its state — the estimate ẑ and
the covariance P — is passed explicitly (``init()``, then ``step(state, y, u, d, dt)`` per sample,
as optax's ``init``/``update``). Between samples the model and the covariance,

    dẑ/dt = f(ẑ, u, d),        dP/dt = A P + P Aᵀ + Q,        A = ∂f/∂z (ẑ, u, d),

are integrated together with the classical fixed-step Runge–Kutta method (RK4; the covariance by
RK4's transition matrix of A held over each substep, a congruence that stays positive
semi-definite); at a sample the selected measurements y
update them (H = ∂h/∂z, Joseph form). Both Jacobians are ``jax.jacfwd``
of the plant's one model definition.

The offset-free form (after Muske & Badgwell 2002; Pannocchia & Rawlings 2003) estimates, besides
the state, an integrating **input** disturbance w (one per input) with the plant receiving u + w:
:class:`InputDisturbancePlant` is that augmented model, and the offset-free filter is the same
filter on it. The NMPC predicts with the same augmented model from [ẑ, ŵ], so a constant input
mismatch (a gain error) is estimated and the closed loop has no offset.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .measurements import MeasurementSelection, NoiseModel, select_measurements
from .plant import AbstractPlant

__all__ = [
    "EKFState",
    "EstimatorController",
    "ExtendedKalmanFilter",
    "InputDisturbancePlant",
    "truncated_normal_variance",
]


# ---------------------------------------------------------------------- the offset-free model
class InputDisturbancePlant(AbstractPlant):
    """``plant`` with integrating input disturbances: state ``[z, w]`` (n_z + n_u),

        dz/dt = f(z, u + w, d),    dw/dt = 0,    y = h(z, d),    l = l(z, u + w),

    the disturbance model of offset-free MPC (Pannocchia & Rawlings 2003) with B_d = B. Inputs,
    disturbances and measurements are the plant's; the states ``w_<input>`` are appended.
    """

    plant: AbstractPlant
    state_names: tuple[str, ...] = eqx.field(static=True)
    input_names: tuple[str, ...] = eqx.field(static=True)
    disturbance_names: tuple[str, ...] = eqx.field(static=True)
    measurement_names: tuple[str, ...] = eqx.field(static=True)
    u_nominal: Float[Array, " nu"]
    u_min: Float[Array, " nu"]
    u_max: Float[Array, " nu"]
    d_nominal: Float[Array, " nd"]
    d_min: Float[Array, " nd"]
    d_max: Float[Array, " nd"]

    def __init__(self, plant: AbstractPlant):
        if not isinstance(plant, AbstractPlant):
            raise ValueError(f"plant must be an AbstractPlant; got {type(plant).__name__}.")
        self.plant = plant
        self.state_names = plant.state_names + tuple(f"w_{n}" for n in plant.input_names)
        self.input_names = plant.input_names
        self.disturbance_names = plant.disturbance_names
        self.measurement_names = plant.measurement_names
        self.u_nominal, self.u_min, self.u_max = plant.u_nominal, plant.u_min, plant.u_max
        self.d_nominal, self.d_min, self.d_max = plant.d_nominal, plant.d_min, plant.d_max

    def _split(self, z):
        n = self.plant.n_states
        return z[:n], z[n:]

    def dynamics(self, z, u, d, ops):
        x, w = self._split(z)
        return ops.concat([self.plant.dynamics(x, u + w, d, ops), 0.0 * w])

    def outputs(self, z, d, ops):
        return self.plant.outputs(self._split(z)[0], d, ops)

    def cost(self, z, u, ops):
        x, w = self._split(z)
        return self.plant.cost(x, u + w, ops)

    def is_physical(self, z):
        return self.plant.is_physical(self._split(z)[0]) & jnp.all(jnp.isfinite(z))

    def noise_std_bound(self):
        return self.plant.noise_std_bound()

    def physical_disturbance_range(self):
        return self.plant.physical_disturbance_range()

    def initial_state(self):
        return jnp.concatenate([self.plant.initial_state(), jnp.zeros(self.plant.n_inputs)])

    def steady_state(self, u=None, d=None, **kwargs):
        """``[z_s, 0]`` with z_s the plant's steady state (w is not determined by rhs = 0)."""
        zs = self.plant.steady_state(u, d, **kwargs)
        return jnp.concatenate([zs, jnp.zeros(self.plant.n_inputs)])


# ---------------------------------------------------------------------- settings helpers
def truncated_normal_variance(std, bound) -> np.ndarray:
    """Variance of σ·ξ, ξ ~ N(0, 1) truncated to ±a with a = bound/σ (docs/model.md
    "Measurements and noise"): σ²(1 − 2aφ(a)/(2Φ(a) − 1)); 0 where σ = 0."""
    from scipy.stats import truncnorm

    std, bound = np.asarray(std, dtype=float), np.asarray(bound, dtype=float)
    safe = np.where(std > 0, std, 1.0)
    a = np.where(std > 0, bound / safe, 1.0)
    return np.where(std > 0, std**2 * truncnorm(-a, a).var(), 0.0)


def _covariance(value, n: int, name: str) -> np.ndarray:
    """A covariance from a (n, n) matrix or its (n,) diagonal; ValueError unless symmetric PD."""
    arr = np.asarray(value, dtype=float)
    if arr.shape == (n,):
        arr = np.diag(arr)
    if arr.shape != (n, n):
        raise ValueError(f"{name} must have shape ({n}, {n}) or ({n},); got shape {arr.shape}.")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite.")
    if not np.allclose(arr, arr.T, rtol=1e-12, atol=0.0):
        raise ValueError(f"{name} must be symmetric.")
    try:
        np.linalg.cholesky(arr)
    except np.linalg.LinAlgError:
        raise ValueError(f"{name} must be positive definite.") from None
    return arr


class EKFState(NamedTuple):
    """The filter's state: estimate ``z`` (n,), covariance ``P`` (n, n) and ``nis``, the
    normalised innovation squared νᵀS⁻¹ν of the last update (NaN before the first)."""

    z: Float[Array, " n"]
    P: Float[Array, "n n"]
    nis: Float[Array, ""]


# ---------------------------------------------------------------------- the filter
class ExtendedKalmanFilter(eqx.Module):
    """Continuous–discrete EKF for any :class:`~distil_jax.AbstractPlant` (module doc).

    **Arguments:** ``plant``; ``measurements``: names of the candidate measurements it uses (all
    if None; :func:`~distil_jax.select_measurements`); keywords:

    - ``disturbance_model``: None (the plain filter) or ``"input"`` (the offset-free form: the
      filter runs on :class:`InputDisturbancePlant`, its state is ``[z, w]``);
    - ``noise``: the :class:`~distil_jax.NoiseModel` R comes from (default the plant's):
      R = diag of the truncated normals' variances; or ``R`` directly ((k, k) or (k,));
    - ``Q`` (per unit time) and ``P0``: (n, n) or their (n,) diagonals. Defaults, with
      s_i = max(|z_s,i|, 1) the size of state i at the nominal steady state z_s: P0 = (0.25 s)²
      (a run's equimolar start is within 2σ of the steady state, |Δx| ≤ 0.5), Q = (10⁻³ s)² per
      minute (model error: keeps P from collapsing so the filter keeps listening); for w, with
      s = max(|u⁰|, 1): P0 = (0.1 s)² (a 10 % gain error), Q = (0.01 s)² per minute (a random
      walk that tracks it within tens of minutes);
    - ``z0``: the initial estimate (default the nominal steady state, [z_s, 0] with w);
    - ``max_substep``: the longest RK4 step (default 1/ρ(A(z0)): RK4 is stable for h|λ| < 2.78
      and the covariance equation's eigenvalues are the sums λ_i + λ_j);
    - ``nis_limit``: if given, an update whose NIS exceeds it raises as a divergence (default
      None: NIS is returned in the state, not checked; a consistent filter has E[NIS] = k,
      and a plant–model mismatch the filter cannot represent keeps it far above, e.g. ≈ 2 500
      for the column under a gain error [1.1, 0.9] with k = 4, docs/estimation.md).

    **Raises** ValueError for an unknown measurement name, an unknown ``disturbance_model``, a
    covariance that is not symmetric positive definite or has the wrong shape.
    """

    plant: AbstractPlant
    selection: MeasurementSelection
    R: Float[Array, "k k"]
    Q: Float[Array, "n n"]
    P0: Float[Array, "n n"]
    z0: Float[Array, " n"]
    max_substep: float = eqx.field(static=True)
    nis_limit: float = eqx.field(static=True)
    disturbance_model: str | None = eqx.field(static=True)

    def __init__(
        self,
        plant: AbstractPlant,
        measurements: Sequence[str] | None = None,
        *,
        disturbance_model: str | None = None,
        noise: NoiseModel | None = None,
        R=None,
        Q=None,
        P0=None,
        z0=None,
        max_substep: float | None = None,
        nis_limit: float | None = None,
    ):
        if not isinstance(plant, AbstractPlant):
            raise ValueError(f"plant must be an AbstractPlant; got {type(plant).__name__}.")
        if disturbance_model not in (None, "input"):
            raise ValueError(
                f"disturbance_model must be None or 'input'; got {disturbance_model!r}."
            )
        base = plant
        model = InputDisturbancePlant(base) if disturbance_model == "input" else base
        self.plant, self.disturbance_model = model, disturbance_model
        self.selection = select_measurements(model, measurements)
        k, n = len(self.selection), model.n_states

        if R is None:
            noise = NoiseModel(base) if noise is None else noise
            if noise.size != model.n_measurements:
                raise ValueError(
                    f"noise has {noise.size} entries; the plant has {model.n_measurements} "
                    "candidate measurements."
                )
            R = truncated_normal_variance(noise.std, noise.bound)[
                np.asarray(self.selection.indices)
            ]
            zero = [nm for nm, v in zip(self.selection.names, R, strict=True) if not v > 0]
            if zero:
                raise ValueError(
                    f"R must be positive definite; noise variance 0 for {zero}: give R."
                )
        self.R = jnp.asarray(_covariance(R, k, "R"))

        z_s = np.asarray(model.steady_state(), dtype=float)
        self.z0 = jnp.asarray(z_s if z0 is None else _vector(z0, n, "z0"))
        scale = np.maximum(np.abs(z_s), 1.0)
        p0_rel, q_rel = np.full(n, 0.25), np.full(n, 1e-3)
        if disturbance_model == "input":
            scale[base.n_states :] = np.maximum(np.abs(np.asarray(base.u_nominal, float)), 1.0)
            p0_rel[base.n_states :], q_rel[base.n_states :] = 0.1, 1e-2
        self.P0 = jnp.asarray(_covariance((p0_rel * scale) ** 2 if P0 is None else P0, n, "P0"))
        self.Q = jnp.asarray(_covariance((q_rel * scale) ** 2 if Q is None else Q, n, "Q"))

        if max_substep is None:
            A = jax.jacfwd(lambda z: model.rhs(z, model.u_nominal, model.d_nominal))(self.z0)
            rho = float(np.max(np.abs(np.linalg.eigvals(np.asarray(A)))))
            max_substep = 1.0 / rho if rho > 0 else math.inf
        if not float(max_substep) > 0:
            raise ValueError(f"max_substep must be > 0; got {max_substep!r}.")
        self.max_substep = float(max_substep)
        self.nis_limit = math.inf if nis_limit is None else float(nis_limit)
        if not self.nis_limit > 0:
            raise ValueError(f"nis_limit must be > 0; got {nis_limit!r}.")

    @property
    def measurement_names(self) -> tuple[str, ...]:
        return self.selection.names

    def init(self) -> EKFState:
        """The initial state: estimate ``z0``, covariance ``P0``."""
        return EKFState(self.z0, self.P0, jnp.asarray(jnp.nan, dtype=jnp.float64))

    def predict(self, state: EKFState, u, d, dt: float) -> EKFState:
        """The estimate and covariance integrated over ``dt`` with u and d held (RK4)."""
        return _predict(
            self, state, *self._inputs(u, d), jnp.asarray(float(dt)), self._substeps(dt)
        )

    def update(self, state: EKFState, y, d) -> EKFState:
        """The measurement update on the candidate measurements ``y`` (n_measurements,)."""
        return _update(self, state, self._measurement(y), self._inputs(None, d)[1])

    def step(self, state: EKFState, y, u, d, dt: float) -> EKFState:
        """:meth:`predict` over ``dt`` with the input ``u`` applied since the last sample, then
        :meth:`update` on ``y``; one jitted call.

        **Raises** (Equinox runtime error) if ``y`` is not finite, or the estimate diverged: not
        finite, or the update's NIS above ``nis_limit``.
        """
        u, d = self._inputs(u, d)
        return _step(
            self, state, self._measurement(y), u, d, jnp.asarray(float(dt)), self._substeps(dt)
        )

    def _substeps(self, dt) -> int:
        dt = float(dt)
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a finite number > 0; got {dt!r}.")
        return max(1, math.ceil(dt / self.max_substep - 1e-9))

    def _measurement(self, y):
        y = jnp.asarray(y, jnp.float64)
        m = self.plant.n_measurements
        if y.shape != (m,):
            raise ValueError(
                f"y must have shape ({m},), all candidate measurements; got {y.shape}."
            )
        return y

    def _inputs(self, u, d):
        p = self.plant
        if u is not None:
            u = jnp.asarray(u, jnp.float64)
            if u.shape != (p.n_inputs,):
                raise ValueError(f"u must have shape ({p.n_inputs},); got {u.shape}.")
        d = jnp.asarray(d, jnp.float64)
        if d.shape != (p.n_disturbances,):
            raise ValueError(f"d must have shape ({p.n_disturbances},); got {d.shape}.")
        return u, d


def _vector(value, n: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be {n} finite numbers; got shape {arr.shape}.")
    return arr


def _predict_core(ekf: ExtendedKalmanFilter, state: EKFState, u, d, dt, substeps: int):
    f = lambda z: ekf.plant.rhs(z, u, d)
    h, n = dt / substeps, state.z.shape[0]
    eye = jnp.eye(n)

    # Per substep: ẑ by RK4; A held over the substep at its midpoint estimate, where RK4 on the
    # linear dP/dt = A P + P Aᵀ + Q is P ↦ T P Tᵀ + Q_h with T = Σ_{k≤4} (hA)^k / k! (RK4's own
    # transition matrix) and Q_h = h/2 (Q + T Q Tᵀ) (trapezoid rule). The congruence keeps P
    # positive semi-definite in round-off (after an update P is nearly singular in the well
    # measured directions); one Jacobian and seven matrix products per substep.
    def substep(carry, _):
        z, P = carry
        k1 = f(z)
        z_mid = z + 0.5 * h * k1
        A = jax.jacfwd(f)(z_mid)
        k2 = f(z_mid)
        k3 = f(z + 0.5 * h * k2)
        k4 = f(z + h * k3)
        hA = h * A
        T = eye + hA @ (eye + hA / 2 @ (eye + hA / 3 @ (eye + hA / 4)))
        P = T @ P @ T.T + 0.5 * h * (ekf.Q + T @ ekf.Q @ T.T)
        return (z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), 0.5 * (P + P.T)), None

    (z, P), _ = jax.lax.scan(substep, (state.z, state.P), None, length=substeps)
    return EKFState(z, P, state.nis)


def _update_core(ekf: ExtendedKalmanFilter, state: EKFState, y, d):
    y = eqx.error_if(y, ~jnp.all(jnp.isfinite(y)), "ExtendedKalmanFilter: y is not finite.")
    h = lambda z: ekf.selection(ekf.plant.measurements(z, d))
    z, P = state.z, state.P
    H = jax.jacfwd(h)(z)
    nu = ekf.selection(y) - h(z)
    S = H @ P @ H.T + ekf.R
    cho = jax.scipy.linalg.cho_factor(S)
    K = jax.scipy.linalg.cho_solve(cho, H @ P).T  # P Hᵀ S⁻¹ (P and S symmetric)
    nis = nu @ jax.scipy.linalg.cho_solve(cho, nu)
    IKH = jnp.eye(z.shape[0]) - K @ H
    P = IKH @ P @ IKH.T + K @ ekf.R @ K.T  # Joseph form: stays symmetric PSD in round-off
    z = z + K @ nu
    bad = ~(jnp.all(jnp.isfinite(z)) & jnp.all(jnp.isfinite(P)) & (nis <= ekf.nis_limit))
    z = eqx.error_if(
        z,
        bad,
        "ExtendedKalmanFilter: the estimate diverged (not finite, or the normalised innovation "
        "squared above nis_limit).",
    )
    return EKFState(z, 0.5 * (P + P.T), nis)


# dt is traced (a new sample time does not recompile); the number of substeps is static.
@eqx.filter_jit
def _predict(ekf, state, u, d, dt, substeps):
    return _predict_core(ekf, state, u, d, dt, substeps)


@eqx.filter_jit
def _update(ekf, state, y, d):
    return _update_core(ekf, state, y, d)


@eqx.filter_jit
def _step(ekf, state, y, u, d, dt, substeps):
    return _update_core(ekf, _predict_core(ekf, state, u, d, dt, substeps), y, d)


# ---------------------------------------------------------------------- estimator + NMPC
class EstimatorController:
    """Output-feedback NMPC: a :class:`~distil_jax.controllers.SampledController` that updates
    an :class:`ExtendedKalmanFilter` from the noisy measurements y at each sample and solves the
    NMPC from the estimate (the NMPC's ``z``); the true state is never used for control.

    With the offset-free filter the NMPC is built on the same :class:`InputDisturbancePlant`, so
    its prediction holds the estimated input disturbance ŵ constant over the horizon and charges
    the stage cost at u + ŵ.

    **Arguments:** ``estimator``; ``nmpc``: an :class:`~distil_jax.NMPC` on
    ``estimator.plant`` (default: built with ``nmpc_options``; for the column with w, the state
    bounds 0 ≤ x ≤ 1, M ≥ 0, w free); ``tracked``: state names whose estimation error is
    recorded (default the column's x_1 and x_n, else every state).

    After a run: :attr:`records` (per sample ``t``, ``z_hat``, ``z_true`` of the tracked states,
    ``nis``, ``estimator_seconds``), :meth:`summary` and :attr:`nmpc` (its own statistics).
    The true state z passed by the simulator is read only for these records.

    **Raises** ValueError if the NMPC's plant does not match the estimator's.
    """

    def __init__(self, estimator: ExtendedKalmanFilter, nmpc=None, *, tracked=None, **nmpc_options):
        from .column import Column
        from .nmpc import NMPC

        model = estimator.plant
        base = model.plant if isinstance(model, InputDisturbancePlant) else model
        if nmpc is None:
            if isinstance(model, InputDisturbancePlant) and isinstance(base, Column):
                n, nu = base.n_stages, base.n_inputs
                nmpc_options.setdefault("z_min", np.r_[np.zeros(2 * n), np.full(nu, -np.inf)])
                nmpc_options.setdefault("z_max", np.r_[np.ones(n), np.full(n + nu, np.inf)])
            nmpc = NMPC(model, **nmpc_options)
        elif nmpc_options:
            raise ValueError("give either nmpc or nmpc_options, not both.")
        if nmpc.plant.state_names != model.state_names:
            raise ValueError(
                f"the NMPC's plant has states {len(nmpc.plant.state_names)}, the estimator's "
                f"{model.n_states}; build the NMPC on estimator.plant."
            )
        if tracked is None:
            tracked = ("x1", f"x{base.n_stages}") if isinstance(base, Column) else base.state_names
        unknown = [s for s in tracked if s not in base.state_names]
        if unknown:
            raise ValueError(f"unknown state name(s) {unknown} in tracked.")
        self.estimator, self.nmpc, self.base = estimator, nmpc, base
        self.tracked = tuple(tracked)
        self._idx = np.array([base.state_names.index(s) for s in self.tracked])
        self.reset()

    def reset(self) -> None:
        """Back to the initial estimate; clear the records and the NMPC."""
        self.nmpc.reset()
        self.state = self.estimator.init()
        self._last: tuple[float, np.ndarray, np.ndarray] | None = None
        self.records: dict[str, list] = {
            k: [] for k in ("t", "z_hat", "z_true", "w_hat", "nis", "estimator_seconds")
        }

    def _control(self, t: float, y, d) -> np.ndarray:
        """The estimate from y, then the NMPC on it (the controller proper: no true state)."""
        ekf, d = self.estimator, np.asarray(d, dtype=float)
        tic = time.perf_counter()
        if self._last is None:
            state = ekf.update(self.state, y, d)
        else:
            t_prev, u_prev, d_prev = self._last
            state = ekf.step(self.state, y, u_prev, d_prev, t - t_prev)
        z_hat = np.asarray(state.z)  # blocks until the step is done
        seconds = time.perf_counter() - tic
        self.state = state
        u = np.asarray(self.nmpc(t, z_hat, None, d), dtype=float)
        self._last = (float(t), u, d)
        n = self.base.n_states
        rec = self.records
        rec["t"].append(float(t))
        rec["z_hat"].append(z_hat[:n][self._idx])
        rec["w_hat"].append(z_hat[n:])
        rec["nis"].append(float(state.nis))
        rec["estimator_seconds"].append(seconds)
        return u

    def __call__(self, t, z, y, d) -> np.ndarray:
        u = self._control(float(t), y, d)
        # Bookkeeping only: the estimation error against the true state.
        self.records["z_true"].append(np.asarray(z, dtype=float)[self._idx])
        return u

    def estimation_error(self) -> np.ndarray:
        """ẑ − z of the tracked states per sample, (n_samples, n_tracked)."""
        return np.asarray(self.records["z_hat"]) - np.asarray(self.records["z_true"])

    def summary(self) -> dict:
        """RMS estimation error per tracked state, the median estimator step (s), the median NIS
        and the number of updates with NIS > 100·k (an inconsistent filter: the estimate has
        left what the model and noise explain), and the NMPC's :meth:`~distil_jax.NMPC.summary`."""
        err = self.estimation_error()
        secs = np.asarray(self.records["estimator_seconds"])
        nis = np.asarray(self.records["nis"])
        k = len(self.estimator.selection)
        return {
            "estimator_rms_error": {
                s: float(np.sqrt(np.mean(err[:, i] ** 2))) if err.size else math.nan
                for i, s in enumerate(self.tracked)
            },
            "estimator_seconds_median": float(np.median(secs)) if secs.size else math.nan,
            "nis_median": float(np.median(nis)) if nis.size else math.nan,
            "n_inconsistent": int(np.sum(nis > 100 * k)),
            "nmpc": self.nmpc.summary(),
        }
