"""The NMPC baseline κ_mpc (paper §5.1; docs/nmpc.md) on CasADi + IPOPT, for any plant.

Direct transcription of the optimal-control problem over the horizon with **implicit Euler** on the
plant's own model (:func:`distil_jax.nmpc.model.casadi_rhs`, the same equations the JAX simulator
integrates): with ``h`` the sample time and ``N = horizon / h`` intervals (for the column
20 min / 0.5 min = 40, i.e. the paper's N_H = 41 time points ``t_0 … t_N``),

    min   Σ_{k=0}^{N-1} h · l(z_{k+1}, u_k)                    (the stage cost at the points)
    s.t.  z_{k+1} = z_k + h f(z_{k+1}, u_k, d)                  k = 0 … N-1   (implicit Euler)
          z_0 = measured state,  d = current disturbance held over the horizon
          u_min ≤ u_k ≤ u_max,  z_min ≤ z_{k+1} ≤ z_max

The state bounds default to none; for the column they are 0 ≤ x ≤ 1, M ≥ 0 (docs/nmpc.md).
The integral of the stage cost is the right-endpoint rectangle rule, consistent with implicit
Euler: the input ``u_k`` held over ``[t_k, t_{k+1}]`` is charged with the state it produces at
``t_{k+1}``; the state cost at ``t_0`` cannot be influenced and is left out. The first input
``u_0`` is applied for one sample (zero-order hold), then the problem is solved again (receding
horizon).

Accuracy of the column's prediction (tested in ``tests/test_nmpc.py``): one implicit-Euler step per
30-s sample is first-order accurate and misrepresents the fast liquid-hydraulic modes (τ_L = 0.063
min per tray). For a mode with time constant τ the exact one-sample response to a held input is (1 −
e^{−r}) of its quasi-steady displacement and implicit Euler's r/(1 + r), r = h/τ: at most ≈ 23 % of
the exact change apart (r ≈ 2), stable for every r. Measured against the plant simulator (Tsit5,
rtol 1e-6) over the first sample: 15–20 % of the one-sample change of the state (‖·‖∞ ≈ 0.007 after
a step of all three disturbances to their range ends from the steady state, ≈ 0.03 from the
equimolar start); the error halves with the step (first order). The tests assert ≤ 30 % and the
first-order decrease.

Speed (``benchmarks/bench_online.py`` times it): the NLP is built once in SX and solved with
``expand=True``, IPOPT's exact Hessian and MUMPS; each solve is warm-started from the previous
solution shifted by one interval (the last interval repeated). Small ``bound_push``/
``bound_frac`` keep IPOPT from moving that warm start away from the bounds (x_25 ≈ 0.99 sits
close to x ≤ 1). The warm start shifts the multipliers too (``lam_x``, ``lam_g``), and the solves
after the first then start from them (IPOPT's ``warm_start_init_point``): that skips IPOPT's
least-squares estimate of the constraint multipliers (one factorisation of the KKT matrix) and,
in operation, about one iteration in ten, for the same solutions (the applied inputs agree with a
primal-only warm start to IPOPT's tolerance; ``tests/test_nmpc.py``).

Failures never stop a run: when IPOPT does not report success (iteration limit, restoration
failure, …) or raises, the previously applied input is held (the nominal input, clipped to the
bounds, before the first successful solve), the failure is counted and recorded in
:attr:`NMPC.stats`, and the next solve is warm-started from the last good solution shifted again.
"""

from __future__ import annotations

import contextlib
import math
import signal
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass
from typing import Any

import casadi as ca
import numpy as np

from ..column import Column
from ..plant import AbstractPlant
from ._settings import _check_ordered, _check_settings, _ipopt_options, _state_bounds, _vector
from .model import casadi_rhs, casadi_stage_cost

__all__ = ["NMPC", "NMPCSolveRecord", "NMPCPrediction"]

_CONFIGURATION_ERRORS = ("Invalid_Option", "Invalid_Problem_Definition")


@contextlib.contextmanager
def _interrupts_reach_the_caller():
    """Ctrl-C during an IPOPT solve stops the run instead of failing one solve.

    CasADi turns the KeyboardInterrupt raised in its signal check into an IPOPT exception
    (status ``NonIpopt_Exception_Thrown``) or, raised inside a function evaluation, into a
    RuntimeError; either would count as a failed solve and let the run go on. Under Python's
    default SIGINT handler (main thread only) the signal is recorded and re-raised once the
    solve returns; any other handler is left alone.
    """
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGINT) is not signal.default_int_handler
    ):
        yield
        return
    seen = []

    def handler(signum, frame):
        seen.append(signum)
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, handler)
    try:
        yield
    except RuntimeError:
        # Caught inside a function evaluation, the interrupt comes out as CasADi's RuntimeError
        # (an evaluation error) instead of a failed solve: it is still the user's Ctrl-C.
        if seen:
            raise KeyboardInterrupt from None
        raise
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if seen:
        raise KeyboardInterrupt


@dataclass(frozen=True)
class NMPCSolveRecord:
    """One IPOPT solve: sample time ``t`` (min), IPOPT ``status`` string, ``success``,
    ``iterations``, ``wall_time`` (s, measured around the solver call), ``objective`` (the
    discretised stage cost over the horizon, NaN if the solve raised) and the ``u`` applied."""

    t: float
    status: str
    success: bool
    iterations: int
    wall_time: float
    objective: float
    u: tuple[float, ...]


@dataclass(frozen=True)
class NMPCPrediction:
    """The open-loop plan of the last successful solve.

    ``t``: (N+1,) minutes from the solve's sample time; ``z``: (N+1, n_states) with ``z[0]`` the
    measured state; ``u``: (N, n_u), ``u[k]`` held on ``[t[k], t[k+1]]``.
    """

    t: np.ndarray
    z: np.ndarray
    u: np.ndarray


class NMPC:
    """Receding-horizon NMPC with full-state feedback for any
    :class:`~distil_jax.AbstractPlant`; a :class:`~distil_jax.controllers.SampledController`.

    ``u = ctrl(t, z, y, d)`` solves the problem above from the exact state ``z`` (n_states,) with
    the current disturbance ``d`` (n_d,) held over the horizon; ``y`` (the noisy measurements) is
    ignored — the paper's κ_mpc sees the true state. Returns u (n_u,), always inside
    ``[u_min, u_max]`` (for the column u = [L_T, V_B] in kmol/min).

    Arguments: ``plant`` (default: the paper's column) and, as keywords, ``sample_time`` h (in
    the plant's time unit, minutes for the shipped plants; 0.5 = 30 s), ``horizon`` (20; a
    multiple of h), ``u_min``/``u_max`` (default: the plant's input bounds), ``z_min``/``z_max``
    (state bounds, scalars or (n_z,), default none) or, for the column only, ``x_min``/``x_max``
    (composition bounds, default 0/1, scalars or per stage) and ``M_min`` (holdup lower bound,
    default 0), ``max_iter`` (IPOPT iteration limit per solve), ``tol`` (IPOPT ``tol``),
    ``mu_init`` (initial barrier parameter of the first solve, or of every solve without
    ``dual_warm_start``), ``warm_mu_init`` (that of the solves started from the shifted
    multipliers: they start near the optimum, so the barrier starts near where it ends),
    ``objective_scale`` (IPOPT ``obj_scaling_factor``), ``warm_start`` (shifted
    warm start from the previous solution, default True), ``dual_warm_start`` (shift the
    multipliers too and start IPOPT from them, default True; only with ``warm_start``) and
    ``ipopt_options`` (extra IPOPT options, e.g. ``{"print_level": 5}``; they override the
    defaults).

    After (or during) a run: :attr:`stats` is the list of :class:`NMPCSolveRecord`,
    :attr:`n_failures` the number of failed solves, :meth:`summary` a dict of timing/iteration
    statistics and :attr:`prediction` the last successful plan. :meth:`reset` clears all of it
    (the warm start, the held input and the records) before a new run.

    Raises ValueError for a bad setting or bounds, or set-up IPOPT rejects.
    """

    def __init__(
        self,
        plant: AbstractPlant | None = None,
        *,
        sample_time: float = 0.5,
        horizon: float = 20.0,
        u_min=None,
        u_max=None,
        z_min=None,
        z_max=None,
        x_min=None,
        x_max=None,
        M_min=None,
        max_iter: int = 100,
        tol: float = 1e-8,
        mu_init: float = 1e-4,
        warm_mu_init: float = 1e-9,
        objective_scale: float = 1e4,
        warm_start: bool = True,
        dual_warm_start: bool = True,
        ipopt_options: dict[str, Any] | None = None,
    ):
        plant = Column() if plant is None else plant
        if not isinstance(plant, AbstractPlant):
            raise ValueError(
                f"plant must be a distil_jax AbstractPlant (e.g. a Column); got "
                f"{type(plant).__name__}."
            )
        N = _check_settings(
            sample_time, horizon, max_iter, tol, mu_init, objective_scale, warm_mu_init
        )
        nu = plant.n_inputs
        self.plant = plant
        self.max_iter = max_iter
        self.sample_time = float(sample_time)
        self.horizon = float(horizon)
        self.n_intervals = N
        self.u_min = _vector(plant.u_min if u_min is None else u_min, nu, "u_min")
        self.u_max = _vector(plant.u_max if u_max is None else u_max, nu, "u_max")
        _check_ordered("u_min", "u_max", self.u_min, self.u_max)
        if np.any(~np.isfinite(self.u_min)) or np.any(~np.isfinite(self.u_max)):
            raise ValueError("input bounds u_min/u_max must be finite.")
        self.z_min, self.z_max = _state_bounds(plant, z_min, z_max, x_min, x_max, M_min)
        self.warm_start = bool(warm_start)
        self.dual_warm_start = self.warm_start and bool(dual_warm_start)
        self._u_nominal = np.clip(np.asarray(plant.u_nominal, float), self.u_min, self.u_max)
        self.ipopt_options = _ipopt_options(max_iter, tol, mu_init, objective_scale, ipopt_options)
        # The dual warm start's IPOPT instance; options given by the caller still win.
        self.warm_ipopt_options = {
            **self.ipopt_options,
            "warm_start_init_point": "yes",
            "mu_init": float(warm_mu_init),
            **(ipopt_options or {}),
        }
        self._build()
        self.reset()

    @classmethod
    def mismatch_aware(cls, plant: AbstractPlant, mismatch, **options) -> NMPC:
        """The mismatch-aware NMPC: this NMPC on the model of a controller that knows
        ``mismatch`` (:meth:`~distil_jax.Mismatch.model`: the true plant's parameters, the gain
        error folded in), with the plant's state bounds; ``options`` as for :class:`NMPC`. The
        reference of every "to aware" ratio (the mismatch study; docs/mismatch_study.md)."""
        model = mismatch.model(plant)
        return cls(model, **getattr(model, "state_bounds", {}), **options)

    @property
    def column(self) -> AbstractPlant:
        """The plant (the name from when the NMPC was the column's only)."""
        return self.plant

    # ------------------------------------------------------------------ the NLP
    def _build(self) -> None:
        plant, N, h = self.plant, self.n_intervals, self.sample_time
        nz, nu = plant.n_states, plant.n_inputs
        f = casadi_rhs(plant)
        cost = casadi_stage_cost(plant)
        z0 = ca.SX.sym("z0", nz)
        d = ca.SX.sym("d", plant.n_disturbances)
        U = ca.SX.sym("U", nu, N)
        Z = ca.SX.sym("Z", nz, N)  # Z[:, k] = z_{k+1}
        g, J = [], 0
        z_prev = z0
        for k in range(N):
            zk1, uk = Z[:, k], U[:, k]
            g.append(zk1 - z_prev - h * f(zk1, uk, d))
            J += h * cost(zk1, uk)
            z_prev = zk1
        # Interleave [u_0, z_1, u_1, z_2, …]: a banded KKT matrix in time order.
        w = ca.vec(ca.vertcat(U, Z))
        nlp = {"x": w, "p": ca.vertcat(z0, d), "f": J, "g": ca.vertcat(*g)}
        self._solver = self._nlpsol("nmpc", nlp, self.ipopt_options)
        # The solves after the first start from the shifted multipliers as well: a second
        # IPOPT instance of the same NLP with warm_start_init_point (the first solve, and a
        # solve with nothing to shift, keeps IPOPT's own initialisation).
        self._warm_solver = (
            self._nlpsol("nmpc_warm", nlp, self.warm_ipopt_options)
            if self.dual_warm_start
            else self._solver
        )
        block_lo = np.concatenate([self.u_min, self.z_min])
        block_hi = np.concatenate([self.u_max, self.z_max])
        self._lbw = np.tile(block_lo, N)
        self._ubw = np.tile(block_hi, N)
        self._ng = nz * N

    def _nlpsol(self, name: str, nlp: dict, ipopt_options: dict[str, Any]) -> ca.Function:
        opts = {"expand": True, "print_time": False, "error_on_fail": False, "ipopt": ipopt_options}
        try:
            return ca.nlpsol(name, "ipopt", nlp, opts)
        except RuntimeError as err:  # IPOPT checks its options when the solver is created
            raise ValueError(
                f"IPOPT rejected the NMPC set-up; check ipopt_options {ipopt_options}: "
                f"{str(err).splitlines()[-1]}"
            ) from None

    def _pack(self, U: np.ndarray, Z: np.ndarray) -> np.ndarray:
        """(N, n_u) inputs and (N, n_z) states z_1..z_N → the interleaved decision vector."""
        return np.concatenate([U, Z], axis=1).reshape(-1)

    def _unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        nu = self.plant.n_inputs
        blocks = np.asarray(w, dtype=float).reshape(self.n_intervals, nu + self.plant.n_states)
        return blocks[:, :nu].copy(), blocks[:, nu:].copy()

    # ------------------------------------------------------------------ controller protocol
    def reset(self) -> None:
        """Forget the warm start, the held input and the solve records (call before a run)."""
        self._guess: tuple[np.ndarray, np.ndarray] | None = None
        # The multipliers (lam_x, lam_g) of the last successful solve, shifted with _guess.
        self._duals: tuple[np.ndarray, np.ndarray] | None = None
        self._u_prev = self._u_nominal.copy()
        self.stats: list[NMPCSolveRecord] = []
        self.prediction: NMPCPrediction | None = None

    @property
    def n_failures(self) -> int:
        """Solves since :meth:`reset` that did not succeed (their input was the held one)."""
        return sum(not r.success for r in self.stats)

    def _initial_guess(self, z: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The decision vector to start from and, for a dual warm start, the multipliers
        (``{"lam_x0": …, "lam_g0": …}``, else ``{}``)."""
        N = self.n_intervals
        duals: dict[str, np.ndarray] = {}
        if self._guess is None or not self.warm_start:
            U = np.tile(self._u_prev, (N, 1))
            Z = np.tile(z, (N, 1))
        else:
            U, Z = (_shift(a) for a in self._guess)
            self._guess = (U, Z)  # a failed solve next time shifts again from here
            if self._duals is not None:
                nb, nz = self.plant.n_inputs + self.plant.n_states, self.plant.n_states
                lam_x, lam_g = self._duals
                lam_x = _shift(lam_x.reshape(N, nb)).reshape(-1)
                lam_g = _shift(lam_g.reshape(N, nz)).reshape(-1)
                self._duals = (lam_x, lam_g)
                duals = {"lam_x0": lam_x, "lam_g0": lam_g}
        w0 = self._pack(U, Z)
        return np.clip(w0, self._lbw, self._ubw), duals

    def _check_call(self, z, d) -> tuple[np.ndarray, np.ndarray]:
        plant = self.plant
        nz, nd = plant.n_states, plant.n_disturbances
        z = np.asarray(z, dtype=float)
        if z.shape != (nz,):
            raise ValueError(
                f"NMPC needs the full state z = {_names(plant.state_names)} of shape ({nz},); "
                f"got shape {z.shape}."
            )
        d_names = _names(plant.disturbance_names)
        if d is None:
            raise ValueError(f"NMPC needs the current disturbance d = {d_names}; got None.")
        d = np.asarray(d, dtype=float)
        if d.shape != (nd,):
            raise ValueError(f"d must have shape ({nd},) = {d_names}; got shape {d.shape}.")
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(d))):
            raise ValueError("NMPC got a non-finite state or disturbance.")
        return z, d

    def _solve(self, w0: np.ndarray, p: np.ndarray, duals: dict[str, np.ndarray]):
        """One IPOPT solve from ``w0`` (and the multipliers ``duals``, if any): (status,
        success, iterations, objective, w or None, (lam_x, lam_g) or None, wall seconds)."""
        solver = self._warm_solver if duals else self._solver
        start = time.perf_counter()
        lam = None
        try:
            with _interrupts_reach_the_caller():
                sol = solver(x0=w0, p=p, lbx=self._lbw, ubx=self._ubw, lbg=0.0, ubg=0.0, **duals)
            st = solver.stats()
            status = str(st.get("return_status", "unknown"))
            success = bool(st.get("success", False))
            iterations = int(st.get("iter_count", -1))
            if not 0 <= iterations <= self.max_iter:  # IPOPT stopped before iterating
                iterations = -1
            objective = float(sol["f"])
            w = np.asarray(sol["x"], dtype=float).reshape(-1)
            lam = (
                np.asarray(sol["lam_x"], dtype=float).reshape(-1),
                np.asarray(sol["lam_g"], dtype=float).reshape(-1),
            )
            success = success and bool(np.all(np.isfinite(w)))
            success = success and all(bool(np.all(np.isfinite(a))) for a in lam)
        except RuntimeError as err:  # CasADi raises RuntimeError for evaluation errors
            status, success, iterations, objective, w = (
                f"exception: {err}",
                False,
                -1,
                math.nan,
                None,
            )
        wall = time.perf_counter() - start
        if status in _CONFIGURATION_ERRORS:
            # Not a numerical failure of this solve but a wrong set-up: holding the input would
            # hide it for the whole run.
            raise ValueError(
                f"IPOPT rejected the NMPC set-up ({status}); check ipopt_options "
                f"{self.ipopt_options}."
            )
        return status, success, iterations, objective, w, lam, wall

    def __call__(self, t: float, z, y=None, d=None) -> np.ndarray:
        """One receding-horizon step: solve from state ``z`` with disturbance ``d``, return u_0."""
        z, d = self._check_call(z, d)
        w0, duals = self._initial_guess(z)
        p = np.concatenate([z, d])
        status, success, iterations, objective, w, lam, wall = self._solve(w0, p, duals)
        if success:
            U, Z = self._unpack(w)
            self._guess = (U, Z)
            self._duals = lam if self.dual_warm_start else None
            u = np.clip(U[0], self.u_min, self.u_max)
            self.prediction = NMPCPrediction(
                t=self.sample_time * np.arange(self.n_intervals + 1),
                z=np.vstack([z, Z]),
                u=U,
            )
        else:
            u = self._u_prev.copy()
        self._u_prev = u
        self.stats.append(
            NMPCSolveRecord(
                t=float(t),
                status=status,
                success=success,
                iterations=iterations,
                wall_time=wall,
                objective=objective,
                u=tuple(float(v) for v in u),
            )
        )
        return u.copy()

    # ------------------------------------------------------------------ reporting
    def summary(self) -> dict[str, Any]:
        """Solve statistics since :meth:`reset`: counts, wall time (s) median/p95/max/total,
        iterations median/max, and the IPOPT statuses with their counts."""
        walls = np.array([r.wall_time for r in self.stats])
        iters = np.array([r.iterations for r in self.stats if r.iterations >= 0])
        empty = walls.size == 0
        return {
            "n_solves": len(self.stats),
            "n_failures": self.n_failures,
            "wall_time_median": math.nan if empty else float(np.median(walls)),
            "wall_time_p95": math.nan if empty else float(np.percentile(walls, 95)),
            "wall_time_max": math.nan if empty else float(walls.max()),
            "wall_time_total": float(walls.sum()),
            "iterations_median": math.nan if iters.size == 0 else float(np.median(iters)),
            "iterations_max": -1 if iters.size == 0 else int(iters.max()),
            "statuses": dict(Counter(r.status for r in self.stats)),
        }

    def stats_records(self) -> list[dict[str, Any]]:
        """:attr:`stats` as plain dicts (for JSON)."""
        return [asdict(r) for r in self.stats]

    def __repr__(self) -> str:
        return (
            f"NMPC({type(self.plant).__name__}, sample_time={self.sample_time}, "
            f"horizon={self.horizon}, N_H={self.n_intervals + 1}, u_min={self.u_min.tolist()}, "
            f"u_max={self.u_max.tolist()})"
        )


def _shift(a: np.ndarray) -> np.ndarray:
    """Rows (intervals) moved one up, the last repeated: the receding-horizon warm start."""
    return np.concatenate([a[1:], a[-1:]], axis=0)


def _names(names: tuple[str, ...]) -> str:
    """``[a, b, c]``, or ``[a, ..., z]`` for long lists (the column's 50 states)."""
    shown = names if len(names) <= 6 else (names[0], names[1], "...", names[-1])
    return "[" + ", ".join(shown) + "]"
