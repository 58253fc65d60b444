"""Trained policies for online use: a jitted form, evaluation outside JAX, and export to CasADi.

In operation a controller is called once per sample with one fresh measurement vector (a NumPy
array from the plant's data system) and must return two numbers. A jitted JAX call costs its
per-call overhead there — far more than the ≈ 2 kflop of the network. Measured on this 2-core CPU
(``benchmarks/bench_online.py``), NumPy in and out:

* with JAX's default *asynchronous* CPU dispatch ≈ 35–50 µs: XLA hands a computation it deems
  non-trivial (the policy's matrix–vector products) to a worker thread, and fetching the result
  waits for that thread to wake up;
* with *synchronous* dispatch (:func:`use_synchronous_dispatch`, once at the start of the
  controller process) ≈ 10–16 µs: the call runs in the calling thread. JAX's floor is ≈ 7 µs for an
  identity function with NumPy in and out.

:class:`JitPolicy` is the jitted form of any :class:`~distil_jax.policy.AbstractPolicy`, NumPy in
and out, compiled once at construction. For the paper's architecture
(:class:`~distil_jax.policy.MLPPolicy`) two more forms compute the very same function:

* :class:`NumpyPolicy` — NumPy only, ≈ 3–6 µs per call: the diagonal gain H and the sigmoids'
  affine parts are folded into the weights once, so a call is two matrix–vector products and two
  ``tanh`` (σ(x) = ½ + ½ tanh(x/2)), and the input transform ``½ u_max (1 + σ)`` becomes one
  multiply–add.
* :func:`to_casadi` — a ``casadi.Function`` ``y ↦ u`` with the weights as constants, to embed the
  policy in CasADi models (e.g. to simulate or verify it next to the NMPC) or to generate
  self-contained C code for a PLC or embedded target with ``Function.generate()``.

All three agree with the JAX policy to round-off (≈ 1e-15; tested). A NaN in a measurement the
policy reads propagates to ``u``; unread measurements are ignored, as in the JAX policy. Any other
:class:`~distil_jax.policy.AbstractPolicy` is evaluated with :class:`JitPolicy`.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import numpy as np

from .policy import AbstractPolicy, MLPPolicy

__all__ = ["JitPolicy", "NumpyPolicy", "to_casadi", "use_synchronous_dispatch"]


def _repr(kind: str, names: tuple[str, ...], extra: str = "") -> str:
    """``kind(k inputs<extra>: a, b, ...)`` with the first six measurement names."""
    shown = ", ".join(names[:6]) + (", ..." if len(names) > 6 else "")
    return f"{kind}({len(names)} inputs{extra}: {shown})"


def _measurement_vector(y: Any, n: int) -> np.ndarray:
    """``y`` as a float64 array, refused unless it is the full candidate vector (n,)."""
    y = np.asarray(y, dtype=float)
    if y.shape != (n,):
        raise ValueError(
            f"the policy takes the full candidate-measurement vector of shape ({n},); "
            f"got shape {y.shape}."
        )
    return y


def use_synchronous_dispatch() -> None:
    """Make jitted CPU calls of this process run inline, in the calling thread.

    Sets JAX's ``jax_cpu_enable_async_dispatch`` off. For a controller process that calls a
    small jitted policy once per sample, this cuts the call from ≈ 35–50 µs to ≈ 10–16 µs (module
    doc); a training process gains nothing from it. JAX reads the flag once, when it creates its
    CPU backend, so call this before the first JAX computation (right after the imports);
    afterwards it raises instead of silently doing nothing.
    """
    from jax._src import xla_bridge  # no public test for "backend created" exists

    if xla_bridge.backends_are_initialized():
        raise RuntimeError(
            "use_synchronous_dispatch() must run before JAX's first computation: the CPU backend "
            "already exists and reads the dispatch mode only when it is created. Call it at the "
            "start of the process, right after importing distil_jax."
        )
    jax.config.update("jax_cpu_enable_async_dispatch", False)


class JitPolicy:
    """Any policy as a jitted online function: ``JitPolicy(policy)(y) -> u``, NumPy in and out.

    The policy's weights are constants of the compiled function (later changes to ``policy`` do
    not reach it), compiled at construction for the measurement-vector length ``n_candidates``
    (the policy's own ``n_candidates`` when it has one, as :class:`MLPPolicy` does). A vector of
    any other shape is refused before the call, so operation never pauses to recompile. The
    result is a new float64 array ``[L_T, V_B]``. See :func:`use_synchronous_dispatch` for the
    per-call time.
    """

    def __init__(self, policy: AbstractPolicy, n_candidates: int | None = None):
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
        self.n_candidates = n
        self.measurement_names = tuple(policy.measurement_names)
        frozen = jax.tree_util.tree_map(lambda x: np.array(x) if eqx.is_array(x) else x, policy)
        self._fn = jax.jit(lambda y: frozen(y))
        u = np.asarray(self._fn(np.zeros(n)))  # compile now, and check what it returns
        if u.shape != (2,):
            raise ValueError(f"the policy must return 2 inputs [L_T, V_B]; it returned {u.shape}.")

    def __call__(self, y: Any) -> np.ndarray:
        y = _measurement_vector(y, self.n_candidates)
        return np.array(self._fn(y))  # a writable copy, not a read-only view of JAX's buffer

    def __repr__(self) -> str:
        return _repr("JitPolicy", self.measurement_names)


def _folded(policy: MLPPolicy) -> dict[str, np.ndarray]:
    """The policy's weights with H, the sigmoids' ½ factors and the output transform folded in.

    h = σ(W0 (H ∘ ζ) + b0) = ½ + ½ tanh(A ζ + a),          A = ½ W0 diag(H), a = ½ b0
    o = σ(W1 h + b1)       = ½ + ½ tanh(C t + c),          t = tanh(A ζ + a),
                                                           C = ¼ W1, c = ¼ W1 1 + ½ b1
    u = ½ u_max (1 + o)    = ¾ u_max + ¼ u_max tanh(C t + c)
    """
    if not isinstance(policy, MLPPolicy):
        raise TypeError(
            "online evaluation supports the paper's MLPPolicy; got "
            f"{type(policy).__name__}. Evaluate other policies with jax.jit(policy)."
        )
    W0, b0 = np.asarray(policy.W0, float), np.asarray(policy.b0, float)
    W1, b1 = np.asarray(policy.W1, float), np.asarray(policy.b1, float)
    H = np.asarray(policy.H, float)
    u_max = np.asarray(policy.u_max, float)
    return {
        "index": np.asarray(policy.selection.indices, dtype=np.intp),
        "A": np.ascontiguousarray(0.5 * W0 * H[None, :]),
        "a": 0.5 * b0,
        "C": np.ascontiguousarray(0.25 * W1),
        "c": 0.25 * W1.sum(axis=1) + 0.5 * b1,
        "u0": 0.75 * u_max,
        "u1": 0.25 * u_max,
    }


class NumpyPolicy:
    """A trained :class:`MLPPolicy` evaluated with NumPy: ``NumpyPolicy(policy)(y) -> u``.

    ``y`` is the full candidate-measurement vector (m,) as the JAX policy takes it (the policy's
    own measurements are picked from it); the result is a new float64 array ``[L_T, V_B]``.
    The weights are copied at construction: later changes to ``policy`` do not reach it.
    """

    def __init__(self, policy: MLPPolicy):
        w = _folded(policy)
        self.n_candidates = int(policy.n_candidates)
        self.measurement_names = tuple(policy.measurement_names)
        index = w["index"]
        # All candidates in their own order: no gather needed.
        identity = index.shape[0] == self.n_candidates and np.array_equal(
            index, np.arange(self.n_candidates)
        )
        self._index = None if identity else index
        self._A, self._a, self._C, self._c = w["A"], w["a"], w["C"], w["c"]
        self._u0, self._u1 = w["u0"], w["u1"]

    def __call__(self, y: Any) -> np.ndarray:
        y = _measurement_vector(y, self.n_candidates)
        zeta = y if self._index is None else y[self._index]
        t = np.tanh(self._A @ zeta + self._a)
        return self._u0 + self._u1 * np.tanh(self._C @ t + self._c)

    def __repr__(self) -> str:
        return _repr("NumpyPolicy", self.measurement_names, f", width {self._A.shape[0]}")


def to_casadi(policy: MLPPolicy, name: str = "policy"):
    """The policy as a ``casadi.Function`` ``name(y) -> u`` (SX, weights as constants).

    ``y``: the full candidate-measurement vector (m,); ``u``: ``[L_T, V_B]``. Generate C code for a
    deployment target with ``to_casadi(policy).generate("policy.c")``.
    """
    import casadi as ca  # only here: importing distil_jax must not load CasADi

    w = _folded(policy)
    y = ca.SX.sym("y", int(policy.n_candidates))
    zeta = ca.vertcat(*[y[int(i)] for i in w["index"]])
    t = ca.tanh(ca.mtimes(ca.DM(w["A"]), zeta) + ca.DM(w["a"]))
    u = ca.DM(w["u0"]) + ca.DM(w["u1"]) * ca.tanh(ca.mtimes(ca.DM(w["C"]), t) + ca.DM(w["c"]))
    return ca.Function(name, [y], [u], ["y"], ["u"])
