"""Trained policies for online use: a jitted form, evaluation outside JAX, and export to CasADi.

In operation a controller is called once per sample with one fresh measurement vector (a NumPy
array from the plant's data system) and must return the inputs. A jitted JAX call then costs its
per-call dispatch overhead, far more than the ≈ 2 kflop of the network; the forms below trade
generality for a smaller overhead. The measured per-call times are in ``benchmarks/README.md``
(made by ``benchmarks/bench_online.py``) and ``docs/simulation.md`` (Online use).

* :class:`JitPolicy` — the jitted form of any :class:`~distil_jax.policy.AbstractPolicy`, NumPy in
  and out, compiled once at construction. In a controller process, call
  :func:`use_synchronous_dispatch` once at the start: with JAX's default asynchronous CPU
  dispatch the policy's matrix–vector products go to a worker thread, and fetching the result
  waits for that thread; synchronous dispatch runs the call in the calling thread.

For the network policies (:class:`~distil_jax.policy.MLPPolicy`,
:class:`~distil_jax.policy.StatefulMLPPolicy` and :class:`~distil_jax.OffsetFreePolicy`) two more
forms compute the very same function:

* :class:`NumpyPolicy` — NumPy only, so a call has no JAX dispatch at all: the form for a
  network policy in a Python controller process. The diagonal gain H and the sigmoids' affine
  parts are folded into the weights once, so a call is two matrix–vector products and two
  ``tanh`` (σ(x) = ½ + ½ tanh(x/2)), and the output transform ``low + (high − low) σ`` becomes
  one multiply–add.
* :func:`to_casadi` — a ``casadi.Function`` with the weights as constants, to embed the policy in
  CasADi models (e.g. to simulate or verify it next to the NMPC) or to generate self-contained C
  code for a PLC or embedded target with ``Function.generate()``.

**Policies with internal states** (``policy.n_controller_states > 0``). The sampled closed loop
(:func:`~distil_jax.closed_loop.simulate_sampled`) applies u_k = κ(y_k, c_k) at sample k and
integrates dc/dt = f_c(y_k, c) over the sample time with y_k held. The online forms do the same,
with the classical fourth-order Runge–Kutta method in ``substeps`` equal steps of
``dt / substeps`` (:func:`advance_controller_state`; ``dt`` defaults to the study's 0.5 min):
:class:`JitPolicy` and :class:`NumpyPolicy` hold c (``state``, ``reset()``), and each call returns
u and then advances c; :func:`to_casadi` returns the step ``(y, c) ↦ (u, c_next)``. They agree
with each other to round-off and with ``simulate_sampled`` to its tolerances plus the RK4 error.
A static policy has no states: ``state`` is empty and ``dt`` plays no part.

All forms agree with the JAX policy to round-off (≈ 1e-15; tested). A measurement the policy
reads that is NaN or infinite is refused with a ValueError before anything is evaluated (and c
is not advanced): the caller keeps its last input, as for a failed NMPC solve. Measurements the
policy does not read are ignored, as in the JAX policy.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import numpy as np

from .offset_free import OffsetFreePolicy, clamp_excess
from .policy import AbstractPolicy, MLPPolicy, StatefulMLPPolicy

__all__ = [
    "JitPolicy",
    "NumpyPolicy",
    "advance_controller_state",
    "to_casadi",
    "use_synchronous_dispatch",
]

#: The study's sample time in minutes: the default ``dt`` of the online forms.
SAMPLE_TIME = 0.5


def _repr(kind: str, names: tuple[str, ...], extra: str = "") -> str:
    """``kind(k inputs<extra>: a, b, ...)`` with the first six measurement names."""
    shown = ", ".join(names[:6]) + (", ..." if len(names) > 6 else "")
    return f"{kind}({len(names)} inputs{extra}: {shown})"


class _Measurements:
    """The check of one measurement vector: its shape, and finite values where the policy
    reads."""

    def __init__(self, n: int, index, names: tuple[str, ...]):
        self.n, self.index, self.names = n, np.asarray(index, dtype=np.intp), names
        # All candidates in their own order: no gather needed.
        self._all = self.index.shape[0] == n and np.array_equal(self.index, np.arange(n))

    def __call__(self, y: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(y, read)``: ``y`` as a float64 array and the entries the policy reads."""
        y = np.asarray(y, dtype=float)
        if y.shape != (self.n,):
            raise ValueError(
                f"the policy takes the full candidate-measurement vector of shape ({self.n},); "
                f"got shape {y.shape}."
            )
        read = y if self._all else y[self.index]
        if not np.isfinite(read).all():
            j = int(np.flatnonzero(~np.isfinite(read))[0])
            name = self.names[j] if len(self.names) == len(self.index) else "#"
            raise ValueError(
                f"measurement {name} (entry {int(self.index[j])}) is "
                f"{float(read[j])}: a non-finite measurement the policy reads is refused (hold "
                "the last input)."
            )
        return y, read


def _check_timing(dt, substeps) -> tuple[float, int]:
    if not (isinstance(dt, numbers.Real) and not isinstance(dt, bool) and math.isfinite(dt)):
        raise ValueError(f"the sample time dt must be a finite number of minutes; got {dt!r}.")
    if dt <= 0:
        raise ValueError(f"the sample time dt must be > 0 minutes; got {dt}.")
    if not isinstance(substeps, numbers.Integral) or isinstance(substeps, bool) or substeps < 1:
        raise ValueError(f"substeps must be a positive integer; got {substeps!r}.")
    return float(dt), int(substeps)


def _rk4_step(rate, c, h):
    """One classical Runge–Kutta step of dc/dt = rate(c) (NumPy, CasADi or JAX values)."""
    k1 = rate(c)
    k2 = rate(c + (0.5 * h) * k1)
    k3 = rate(c + (0.5 * h) * k2)
    k4 = rate(c + h * k3)
    return c + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def advance_controller_state(policy: AbstractPolicy, y, c, dt: float, substeps: int = 1):
    """c after ``dt`` minutes of dc/dt = ``policy.state_rhs(y, c)`` with ``y`` held (JAX).

    The discretisation of every online form: classical RK4, ``substeps`` equal steps
    (a ``lax.fori_loop``). Jittable; returns c unchanged for a static policy.
    """
    if policy.n_controller_states == 0:
        return c
    h = float(dt) / substeps
    rate = lambda c: policy.state_rhs(y, c)
    return jax.lax.fori_loop(0, substeps, lambda _, c: _rk4_step(rate, c, h), c)


def use_synchronous_dispatch() -> None:
    """Make jitted CPU calls of this process run inline, in the calling thread.

    Sets JAX's ``jax_cpu_enable_async_dispatch`` off. For a controller process that calls a
    small jitted policy once per sample, this removes the wait for JAX's worker thread from every
    call (module doc; the measured times are in ``benchmarks/README.md``); a training process
    gains nothing from it. JAX reads the flag once, when it creates its
    CPU backend, so call this before the first JAX computation (right after the imports);
    afterwards it raises instead of silently doing nothing.

    **Raises** RuntimeError if JAX's backends already exist.
    """
    if _jax_backends_exist():
        raise RuntimeError(
            "use_synchronous_dispatch() must run before JAX's first computation: the CPU backend "
            "already exists and reads the dispatch mode only when it is created. Call it at the "
            "start of the process, right after importing distil_jax."
        )
    jax.config.update("jax_cpu_enable_async_dispatch", False)


def _jax_backends_exist() -> bool:
    # JAX has no public test for "the backends have been created" (jax.extend.backend's
    # functions create them). This is the package's one use of a private JAX module; if a JAX
    # release drops the function, the check is skipped (False) rather than failing the import.
    try:
        from jax._src import xla_bridge
    except ImportError:  # pragma: no cover - depends on the JAX release
        return False
    exists = getattr(xla_bridge, "backends_are_initialized", None)
    return bool(exists()) if callable(exists) else False


def _frozen(policy: AbstractPolicy) -> AbstractPolicy:
    # The policy with its arrays as NumPy copies: constants of a compiled function.
    return jax.tree_util.tree_map(lambda x: np.array(x) if eqx.is_array(x) else x, policy)


def _read_indices(policy: AbstractPolicy, n: int):
    indices = getattr(getattr(policy, "selection", None), "indices", None)
    return np.arange(n) if indices is None else np.asarray(indices, dtype=np.intp)


class _StatefulForm:
    """What the online forms share: the measurement check, the controller state c (``state``,
    ``reset``) and the sample time."""

    n_candidates: int
    measurement_names: tuple[str, ...]
    dt: float
    substeps: int

    def _setup(self, n: int, index, names, c0, dt, substeps) -> None:
        self.n_candidates, self.measurement_names = n, tuple(names)
        self._check = _Measurements(n, index, self.measurement_names)
        self.dt, self.substeps = _check_timing(dt, substeps)
        self._c0 = np.array(c0, dtype=float)
        self._c = self._c0.copy()

    @property
    def n_controller_states(self) -> int:
        return int(self._c0.shape[0])

    @property
    def state(self) -> np.ndarray:
        """The controller state c the next call uses (a copy; empty for a static policy)."""
        return self._c.copy()

    def reset(self) -> None:
        """Restore c to the policy's ``initial_controller_state()``."""
        self._c = self._c0.copy()


class JitPolicy(_StatefulForm):
    """Any policy as a jitted online function: ``JitPolicy(policy)(y) -> u``, NumPy in and out.

    **Arguments:** ``policy`` (an :class:`~distil_jax.policy.AbstractPolicy`); ``n_candidates``
    (the length of the measurement vector; default the policy's own ``n_candidates``);
    ``dt`` (minutes between calls) and ``substeps`` (RK4 steps per call) for a policy with
    internal states (module doc).

    The policy's weights are constants of the compiled function (later changes to ``policy`` do
    not reach it), compiled at construction. A vector of any other shape is refused before the
    call, so operation never pauses to recompile. Each call returns a new float64 array of the
    inputs (``[L_T, V_B]`` for the column) and then advances the policy's states c. In a
    controller process, :func:`use_synchronous_dispatch` cuts the per-call overhead.

    **Raises** TypeError for a non-policy; ValueError for a bad ``n_candidates``, ``dt`` or
    ``substeps``, or a policy that does not return a vector of inputs.
    """

    def __init__(
        self,
        policy: AbstractPolicy,
        n_candidates: int | None = None,
        *,
        dt: float = SAMPLE_TIME,
        substeps: int = 1,
    ):
        if not isinstance(policy, AbstractPolicy):
            raise TypeError(
                f"JitPolicy takes a distil_jax AbstractPolicy; got {type(policy).__name__}."
            )
        n = getattr(policy, "n_candidates", None) if n_candidates is None else n_candidates
        if not isinstance(n, int) or isinstance(n, bool) or n <= 0:
            raise ValueError(
                "n_candidates (the length of the measurement vector the policy reads from) must "
                f"be a positive integer; got {n!r}. Pass it for a policy without n_candidates."
            )
        c0 = np.asarray(policy.initial_controller_state(), dtype=float)
        self._setup(n, _read_indices(policy, n), policy.measurement_names, c0, dt, substeps)
        frozen, dt, substeps = _frozen(policy), self.dt, self.substeps
        if self.n_controller_states == 0:
            self._fn = jax.jit(lambda y: frozen(y))
            u, c1 = np.asarray(self._fn(np.zeros(n))), self._c0  # compile now, and check
        else:

            def step(y, c):
                return frozen.output(y, c), advance_controller_state(frozen, y, c, dt, substeps)

            self._fn = jax.jit(step)
            u, c1 = (np.asarray(a) for a in self._fn(np.zeros(n), self._c0))
        if u.ndim != 1 or u.shape[0] < 1:
            raise ValueError(f"the policy must return a vector of inputs; it returned {u.shape}.")
        if c1.shape != c0.shape:
            raise ValueError(
                f"the policy's state_rhs must return shape {c0.shape} (its "
                f"n_controller_states); got {c1.shape}."
            )

    def __call__(self, y: Any) -> np.ndarray:
        y, _ = self._check(y)
        if self.n_controller_states == 0:
            return np.array(self._fn(y))  # a writable copy, not a read-only view of JAX's buffer
        u, c = self._fn(y, self._c)
        self._c = np.array(c)
        return np.array(u)

    def __repr__(self) -> str:
        return _repr("JitPolicy", self.measurement_names, _state_words(self))


def _state_words(form: _StatefulForm) -> str:
    nc = form.n_controller_states
    return f", {nc} states, dt {form.dt:g}" if nc else ""


@dataclasses.dataclass(frozen=True)
class _Folded:
    """A network policy's weights with H, the sigmoids' ½ factors and the output box folded in.

    With ζ the selected measurements and t = tanh(A ζ + A_c c + a)::

        h = σ(W0 [H ∘ ζ; c] + b0) = ½ + ½ t,   A = ½ W0[:, :k] diag(H), A_c = ½ W0[:, k:], a = ½ b0
        u = low + (high − low) σ(W1 h + b1) = u0 + u1 tanh(C t + e),
                                              C = ¼ W1, e = ¼ W1 1 + ½ b1,
                                              u1 = ½ (high − low), u0 = low + u1
        dc/dt = Wc h + bc = D t + f,          D = ½ Wc, f = ½ Wc 1 + bc

    A static MLPPolicy has no c (``A_c``, ``D`` and ``f`` are empty). An
    :class:`~distil_jax.OffsetFreePolicy` adds its integral path and controlled variables:
    ``u = u0 + u1 tanh(C t + K c + e)`` with K = ½ K_policy, and
    ``dc/dt = B ζ + f − A_w w(c)`` with B = G, f = g₀ − G r, the clamp w (``c_max``) and
    A_w = k_aw (I + P); for the other policies K and B are zero and A_w is None. ``tanh``,
    ``fmax`` and ``fmin`` are NumPy's, or CasADi's for the symbolic form (:meth:`to_casadi`).
    """

    index: np.ndarray
    A: Any
    A_c: Any
    a: Any
    C: Any
    e: Any
    u0: Any
    u1: Any
    D: Any
    f: Any
    K: Any
    B: Any
    c_max: float = 0.0
    A_w: Any = None
    tanh: Callable = np.tanh
    fmax: Callable = np.maximum
    fmin: Callable = np.minimum

    def hidden(self, zeta, c):
        s = self.A @ zeta + self.a
        return self.tanh(s if c is None else s + self.A_c @ c)

    def output(self, t, c=None):
        s = self.C @ t + self.e
        return self.u0 + self.u1 * self.tanh(s if c is None else s + self.K @ c)

    def rate(self, t, zeta, c):
        rate = self.D @ t + self.f + self.B @ zeta
        if self.A_w is None:
            return rate
        return rate - self.A_w @ clamp_excess(c, self.c_max, self.fmax, self.fmin)

    def to_casadi(self) -> _Folded:
        import casadi as ca

        arrays = {
            f.name: ca.DM(getattr(self, f.name))
            for f in dataclasses.fields(self)
            if f.name not in ("index", "tanh", "fmax", "fmin", "c_max")
            and getattr(self, f.name) is not None
        }
        return dataclasses.replace(self, tanh=ca.tanh, fmax=ca.fmax, fmin=ca.fmin, **arrays)


def _folded(policy) -> _Folded:
    if not isinstance(policy, MLPPolicy | StatefulMLPPolicy | OffsetFreePolicy):
        raise TypeError(
            "online evaluation supports the network policies OffsetFreePolicy, MLPPolicy and "
            f"StatefulMLPPolicy; got {type(policy).__name__}. Evaluate other policies with "
            "JitPolicy."
        )
    f64 = lambda a: np.asarray(a, dtype=float)
    W0, b0, W1, b1, H = (f64(getattr(policy, k)) for k in ("W0", "b0", "W1", "b1", "H"))
    k = H.shape[0]
    low, high = f64(policy.u_low), f64(policy.u_high)
    u1 = 0.5 * (high - low)
    nc = int(policy.n_controller_states)
    integral = {"K": np.zeros((W1.shape[0], nc)), "B": np.zeros((nc, k))}
    if isinstance(policy, StatefulMLPPolicy):
        Wc, bc = f64(policy.Wc), f64(policy.bc)
    else:
        Wc, bc = np.zeros((nc, W0.shape[0])), np.zeros((nc,))
    if isinstance(policy, OffsetFreePolicy):
        G = f64(policy.G)
        bc = f64(policy.g0) - G @ f64(policy.reference)
        integral = {"K": 0.5 * f64(policy.K), "B": G}
        integral.update(c_max=float(policy.c_max), A_w=f64(policy.anti_windup_matrix()))
    return _Folded(
        index=np.asarray(policy.selection.indices, dtype=np.intp),
        A=np.ascontiguousarray(0.5 * W0[:, :k] * H[None, :]),
        A_c=np.ascontiguousarray(0.5 * W0[:, k:]),
        a=0.5 * b0,
        C=np.ascontiguousarray(0.25 * W1),
        e=0.25 * W1.sum(axis=1) + 0.5 * b1,
        u0=low + u1,
        u1=u1,
        D=np.ascontiguousarray(0.5 * Wc),
        f=0.5 * Wc.sum(axis=1) + bc,
        **integral,
    )


class NumpyPolicy(_StatefulForm):
    """A network policy evaluated with NumPy: ``NumpyPolicy(policy)(y) -> u``.

    **Arguments:** ``policy``, an :class:`~distil_jax.policy.MLPPolicy`, a
    :class:`~distil_jax.policy.StatefulMLPPolicy` or an :class:`~distil_jax.OffsetFreePolicy`;
    ``dt`` and ``substeps`` as for :class:`JitPolicy` (a stateful policy's c is advanced after
    each call; module doc).

    ``y`` is the full candidate-measurement vector (m,) as the JAX policy takes it (the policy's
    own measurements are picked from it); the result is a new float64 array of the inputs. The
    weights are copied at construction: later changes to ``policy`` do not reach it.

    **Raises** TypeError for another policy class.
    """

    def __init__(
        self,
        policy: MLPPolicy | StatefulMLPPolicy | OffsetFreePolicy,
        *,
        dt: float = SAMPLE_TIME,
        substeps: int = 1,
    ):
        self._w = w = _folded(policy)
        n = int(policy.n_candidates)
        c0 = np.asarray(policy.initial_controller_state(), dtype=float)
        self._setup(n, w.index, policy.measurement_names, c0, dt, substeps)
        self._h = self.dt / self.substeps

    def __call__(self, y: Any) -> np.ndarray:
        _, zeta = self._check(y)
        w = self._w
        if not self.n_controller_states:
            return w.output(w.hidden(zeta, None))
        u = w.output(w.hidden(zeta, self._c), self._c)
        rate = lambda c: w.rate(w.hidden(zeta, c), zeta, c)
        c = self._c
        for _ in range(self.substeps):
            c = _rk4_step(rate, c, self._h)
        self._c = c
        return u

    def __repr__(self) -> str:
        extra = f", width {self._w.A.shape[0]}" + _state_words(self)
        return _repr("NumpyPolicy", self.measurement_names, extra)


def to_casadi(
    policy: MLPPolicy | StatefulMLPPolicy | OffsetFreePolicy,
    name: str = "policy",
    *,
    dt: float = SAMPLE_TIME,
    substeps: int = 1,
):
    """The policy as a ``casadi.Function`` (SX, weights as constants).

    A static :class:`~distil_jax.policy.MLPPolicy`: ``name(y) -> u``. A
    :class:`~distil_jax.policy.StatefulMLPPolicy` or :class:`~distil_jax.OffsetFreePolicy`: the
    sample step ``name(y, c) -> (u, c_next)``, u = κ(y, c) and c_next = c after ``dt`` minutes
    with y held, by RK4 in ``substeps`` steps (module doc; start from
    ``policy.initial_controller_state()``). ``y``: the full
    candidate-measurement vector (m,); ``u``: the inputs. Generate C code for a deployment target
    with ``to_casadi(policy).generate("policy.c")``.

    **Raises** TypeError for another policy class; ValueError for a bad ``dt`` or ``substeps``.
    """
    import casadi as ca  # only here: importing distil_jax must not load CasADi

    dt, substeps = _check_timing(dt, substeps)
    w = _folded(policy).to_casadi()
    y = ca.SX.sym("y", int(policy.n_candidates))
    zeta = ca.vertcat(*[y[int(i)] for i in w.index])
    nc = int(policy.n_controller_states)
    if nc == 0:
        u = w.output(w.hidden(zeta, None))
        return ca.Function(name, [y], [u], ["y"], ["u"])
    c = ca.SX.sym("c", nc)
    u = w.output(w.hidden(zeta, c), c)
    rate = lambda c: w.rate(w.hidden(zeta, c), zeta, c)
    c_next = c
    for _ in range(substeps):
        c_next = _rk4_step(rate, c_next, dt / substeps)
    return ca.Function(name, [y, c], [u, c_next], ["y", "c"], ["u", "c_next"])
