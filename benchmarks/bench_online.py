"""Item 3 — online cost: one NN policy evaluation vs one warm-started NMPC solve.

The NN side is a :class:`distil_jax.policy.MLPPolicy` (κ_all's architecture: 30 inputs, width 30,
weights perturbed like a trained policy's) evaluated on one measurement vector per call. Online
use is timed as it happens in operation: a *fresh* float64 NumPy vector arrives each call and the
two inputs must be back on the host before the next call. Forms timed:

* :class:`distil_jax.online.JitPolicy` — ``jax.jit`` with the weights as constants of the
  compiled function ("jitted, one measurement vector", issue 6), NumPy in and out — in this
  process, with JAX's default asynchronous CPU dispatch, and in a fresh child process after
  :func:`distil_jax.online.use_synchronous_dispatch` (what that module recommends for a controller
  process: the call then runs inline instead of handing the work to a thread and waiting for it).
  The synchronous form is the target figure;
* the same with the input already a device array and the output left on the device (JAX's
  dispatch alone), in both dispatch modes;
* an *empty* jitted function (``y ↦ y[:2]``, no arithmetic) called like :class:`JitPolicy`,
  NumPy in and out, with synchronous dispatch: the floor of any jitted call, against which the
  10⁴× target can be judged;
* :class:`distil_jax.online.NumpyPolicy` (NumPy only, weights folded);
* :func:`distil_jax.online.to_casadi` evaluated through a CasADi ``FunctionBuffer``; and, if a C
  compiler is found, the C code CasADi generates from it, compiled and loaded with
  ``casadi.external`` (the deployment path to a PLC or embedded target).

The NMPC side is :class:`distil_jax.nmpc.controller.NMPC` (CasADi + IPOPT, SPEC §6) driven by the
project's sampled-data closed loop (:func:`distil_jax.closed_loop.simulate_sampled`) from the
nominal steady state through a feed-flow step, so every solve after the first is warm-started from
the previous plan, as in operation. Its wall times are IPOPT's own (measured around the solver
call); the first (cold) solve is excluded.
"""

from __future__ import annotations

import os
import shutil
import statistics
import subprocess
import tempfile
import time

import jax
import numpy as np

from benchmarks import Figure, Result, run_in_child

ITEM = 3
TITLE = "Online cost: policy evaluation vs warm-started NMPC solve"


def _short(label: str) -> str:
    """A row label without its 'NN policy, ' / 'no policy: ' prefix (for the ratio rows)."""
    return label.removeprefix("NN policy, ").removeprefix("no policy: ")


def _per_call(fn, inputs, repeats: int) -> float:
    """Median over ``repeats`` of the mean time of one call over ``inputs`` (fresh vectors)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for y in inputs:
            out = fn(y)
        # Wait for dispatched work (the 'dispatch' form returns before computing), so that it
        # is counted here and does not slow the next form's timing.
        jax.block_until_ready(out)
        times.append((time.perf_counter() - start) / len(inputs))
    return statistics.median(times)


def _compiled_casadi(fc, workdir: str):
    """``fc`` as generated C, compiled and loaded (None without a C compiler or on failure)."""
    import casadi as ca

    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        return None, "no C compiler found"
    src = os.path.join(workdir, "policy_fn.c")
    lib = os.path.join(workdir, "policy_fn.so")
    cwd = os.getcwd()
    try:
        os.chdir(workdir)
        fc.generate("policy_fn.c")
    finally:
        os.chdir(cwd)
    done = subprocess.run(
        [cc, "-O3", "-fPIC", "-shared", src, "-o", lib], capture_output=True, text=True
    )
    if done.returncode != 0:
        return None, f"C compile failed: {done.stderr.strip()[:200]}"
    return ca.external(fc.name(), lib), os.path.basename(cc)


def _buffered(fn, n_in: int):
    """A CasADi Function called through a FunctionBuffer: copy y in, evaluate, copy u out."""
    buf, evaluate = fn.buffer()
    y_buf, u_buf = np.zeros(n_in), np.zeros(2)
    buf.set_arg(0, memoryview(y_buf))
    buf.set_res(0, memoryview(u_buf))

    def call(y, _keep=(buf, fn)):  # the buffer (and its Function) must outlive every call
        y_buf[:] = y
        evaluate()
        return u_buf.copy()

    return call


def _policy_and_inputs():
    """κ_all's architecture with weights perturbed like a trained policy's, 200 fresh measurement
    vectors around the steady state, and the policy's outputs on them (parent and child alike)."""
    import jax.numpy as jnp

    import distil_jax as dj
    from distil_jax.policy import MLPPolicy

    col = dj.Column()
    policy = MLPPolicy(col, jax.random.PRNGKey(0))
    # Perturb the weights like training does (H ≠ 1, biases away from their start).
    leaves, tree = jax.tree_util.tree_flatten(policy)
    keys = jax.random.split(jax.random.PRNGKey(1), len(leaves))
    leaves = [x + 0.2 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys, strict=True)]
    policy = jax.tree_util.tree_unflatten(tree, leaves)
    y0 = np.asarray(col.measurements(col.steady_state(), col.d_nominal))
    rng = np.random.default_rng(0)
    inputs = [y0 + 0.01 * rng.standard_normal(y0.size) for _ in range(200)]
    reference = np.asarray(jax.vmap(policy)(jnp.asarray(np.stack(inputs))))
    return col, policy, inputs, reference


def _check_form(name: str, fn, inputs, reference) -> None:
    got = np.stack([np.asarray(fn(y)) for y in inputs])
    err = float(np.max(np.abs(got - reference)))
    if not err < 1e-12:
        raise RuntimeError(f"online form {name!r} differs from the policy by {err:.1e}")


def _jit_forms(policy, inputs) -> dict:
    import jax.numpy as jnp

    from distil_jax.online import JitPolicy

    online = JitPolicy(policy)  # NumPy in, NumPy out
    y_dev = jnp.asarray(inputs[0])
    return {"jit": online, "jit_dispatch": lambda _y: online._fn(y_dev)}


def _time_forms(forms: dict, inputs, reference, repeats: int) -> dict[str, float]:
    out = {}
    for name, fn in forms.items():
        if name.startswith("jit_dispatch"):
            jax.block_until_ready(fn(None))
        else:
            _check_form(name, fn, inputs, reference)
        out[name] = _per_call(fn, inputs, repeats)
    return out


def _jit_child(repeats: int) -> dict[str, float]:
    """Run in a fresh child process: synchronous dispatch, then the jitted forms' times."""
    from distil_jax.online import use_synchronous_dispatch

    use_synchronous_dispatch()  # raises if JAX had already started here
    _, policy, inputs, reference = _policy_and_inputs()
    times = _time_forms(_jit_forms(policy, inputs), inputs, reference, repeats)
    empty = jax.jit(lambda y: y[:2])  # no arithmetic: the floor of any jitted call
    times["floor"] = _per_call(lambda y: np.array(empty(y)), inputs, repeats)
    return {f"{name}_sync": t for name, t in times.items()}


def _policy_timings(policy, inputs, reference, repeats: int):
    from distil_jax.online import NumpyPolicy, to_casadi

    forms = {**_jit_forms(policy, inputs), "numpy": NumpyPolicy(policy)}
    notes = {}
    fc = to_casadi(policy)
    forms["casadi"] = _buffered(fc, inputs[0].size)
    with tempfile.TemporaryDirectory() as tmp:
        ext, how = _compiled_casadi(fc, tmp)
        notes["c"] = how
        if ext is not None:
            forms["c"] = _buffered(ext, inputs[0].size)
        out = _time_forms(forms, inputs, reference, repeats)
    return out, notes


EKF_FORMS = {"ekf": "κ_mpc^EKF", "ekf_of": "κ_mpc^EKF-OF"}


def _estimator_timings(col, seq, z0, t_end, dt, forms) -> dict[str, dict[str, float]]:
    """Median EKF step and NMPC solve (s) of the output-feedback NMPC in the closed loop
    through ``seq``, after the first two samples (the filter's compilation, the cold solve)."""
    from distil_jax.closed_loop import simulate_sampled
    from distil_jax.studies import mpc_ekf_controller

    out = {}
    for key in forms:
        ctrl = mpc_ekf_controller(col, offset_free=key == "ekf_of", dt=dt)
        simulate_sampled(col, ctrl, seq, z0, t_end, dt=dt, cost_start=None)
        ekf_s = ctrl.records["estimator_seconds"][2:]
        nmpc_s = [r.wall_time for r in ctrl.nmpc.stats[2:] if r.success]
        out[key] = {"ekf_s": float(np.median(ekf_s)), "nmpc_s": float(np.median(nmpc_s))}
    return out


def run(quick: bool = False) -> Result:
    from distil_jax.closed_loop import simulate_sampled
    from distil_jax.disturbances import DisturbanceSequence
    from distil_jax.nmpc.controller import NMPC

    col, policy, inputs, reference = _policy_and_inputs()
    z_ss = col.steady_state()
    repeats = 3 if quick else 30
    pol, pol_notes = _policy_timings(policy, inputs, reference, repeats)
    sync = run_in_child("benchmarks.bench_online:_jit_child", {"repeats": repeats})
    pol = {"jit_sync": sync["jit_sync"], "jit_dispatch_sync": sync["jit_dispatch_sync"], **pol}
    pol["floor_sync"] = sync["floor_sync"]

    # NMPC in closed loop: nominal steady state, F steps 1.0 → 1.2 at t = 1 min.
    n_solves = 4 if quick else 25
    dt = 0.5
    t_end = dt * n_solves
    d0 = np.asarray(col.d_nominal)
    d1 = d0 * np.array([1.2, 1.0, 1.0])
    seq = DisturbanceSequence(np.array([0.0, 1.0, t_end]), np.stack([d0, d1, d1]))
    nmpc = NMPC(col)
    build_start = time.perf_counter()
    simulate_sampled(col, nmpc, seq, z_ss, t_end, dt=dt, cost_start=None)
    loop_s = time.perf_counter() - build_start
    records = nmpc.stats
    warm = [r for r in records[1:] if r.success]
    walls = np.array([r.wall_time for r in warm])
    iters = np.array([r.iterations for r in warm])
    cold = records[0].wall_time
    median, p95 = float(np.median(walls)), float(np.percentile(walls, 95))

    ratios = {k: median / v for k, v in pol.items()}
    ekf = _estimator_timings(col, seq, z_ss, t_end, dt, ("ekf_of",) if quick else EKF_FORMS)
    labels = {
        "jit_sync": "NN policy, JitPolicy (jax.jit, weights constant), synchronous dispatch, "
        "NumPy in → NumPy out",
        "jit_dispatch_sync": "NN policy, jax.jit, synchronous dispatch, device array in, "
        "result left on the device",
        "jit": "NN policy, JitPolicy (jax.jit, weights constant), default async dispatch, "
        "NumPy in → NumPy out",
        "jit_dispatch": "NN policy, jax.jit, default async dispatch, device array in, result "
        "not fetched (dispatch)",
        "numpy": "NN policy, distil_jax.online.NumpyPolicy",
        "casadi": "NN policy, to_casadi, CasADi FunctionBuffer",
        "c": f"NN policy, to_casadi → generated C ({pol_notes['c']} -O3), casadi.external",
        "floor_sync": "no policy: an empty jitted call (y ↦ y[:2]), synchronous dispatch, "
        "NumPy in → NumPy out",
    }
    rows = [[labels[k], f"{v * 1e6:.2f} µs", "", ""] for k, v in pol.items()]
    if "c" not in pol:
        rows.append([f"NN policy, generated C: not timed ({pol_notes['c']})", "", "", ""])
    rows += [
        ["NMPC solve, warm (median)", f"{median * 1e3:.1f} ms", f"{np.median(iters):.0f}", ""],
        ["NMPC solve, warm (p95)", f"{p95 * 1e3:.1f} ms", f"{iters.max()}", ""],
        ["NMPC solve, cold (first)", f"{cold * 1e3:.1f} ms", f"{records[0].iterations}", ""],
    ]
    for key, e in ekf.items():
        name = EKF_FORMS[key]
        rows += [
            [f"{name}: EKF step (median)", f"{e['ekf_s'] * 1e3:.2f} ms", "", "<= 5 ms"],
            [f"{name}: its NMPC solve (median)", f"{e['nmpc_s'] * 1e3:.1f} ms", "", "<= 100 ms"],
            [
                f"ratio {name} step (EKF + NMPC) / JitPolicy call, sync",
                f"{(e['ekf_s'] + e['nmpc_s']) / pol['jit_sync']:.3g}",
                "",
                "",
            ],
            [f"ratio {name} EKF step / NMPC solve", f"{e['ekf_s'] / e['nmpc_s']:.3g}", "", ""],
        ]
    rows += [
        [
            f"ratio NMPC median / {_short(labels[k])}",
            f"{r:.3g}",
            "",
            ">= 1e4" if k == "jit_sync" else "",
        ]
        for k, r in ratios.items()
    ]
    notes = [
        f"{len(warm)} warm-started NMPC solves ({len(records) - 1 - len(warm)} failed) in a "
        f"sampled closed loop (dt = {dt} min, F step 1.0 → 1.2 at t = 1 min); "
        f"loop wall time {loop_s:.1f} s.",
        "NN per-call time: median over repeats of the mean over 200 calls, each with a fresh "
        "NumPy measurement vector and the result on the host (except the device-array rows); "
        "every form is checked against the JAX policy (max difference < 1e-12). The policy's "
        "arithmetic is ≈ 2 kflop: the jitted call's time is JAX's per-call overhead.",
        "Synchronous dispatch (distil_jax.online.use_synchronous_dispatch() before JAX's first "
        "computation, here in a child process): the call runs in the calling thread. "
        "With the default asynchronous dispatch a computation XLA deems non-trivial (the policy's "
        "matrix–vector products) is handed to a worker thread, and fetching the result waits for "
        "that thread to wake up.",
        f"The 10⁴× target needs a call of ≤ {median / 1e4 * 1e6:.1f} µs against this NMPC. "
        f"An empty jitted call (no arithmetic, NumPy in and out, synchronous dispatch) took "
        f"{pol['floor_sync'] * 1e6:.1f} µs here ({ratios['floor_sync']:.2g}×): JAX's per-call "
        + (
            "overhead alone is above it, whatever the policy."
            if ratios["floor_sync"] < 1e4
            else "overhead alone is within it; the rest is the policy's compiled work."
        )
        + " The NumPy and generated-C forms compute the same function without that overhead.",
        "Output-feedback NMPC (distil_jax.studies.mpc_ekf_controller: the EKF on T5, T10, T16, "
        "T21, plain or offset-free, docs/estimation.md) in the same closed loop: the EKF step "
        "(prediction over 30 s and update, jitted, result on the host) and the NMPC solve on "
        "the estimate, medians after the first two samples (compilation, cold solve).",
    ]
    figures = [
        Figure(
            "NMPC solve / NN eval (jit, sync dispatch, NumPy in/out)", ratios["jit_sync"], ">= 1e4"
        ),
        Figure("NMPC solve / NN eval (jit, default async dispatch)", ratios["jit"], ""),
        Figure("NMPC solve / NN eval (NumpyPolicy)", ratios["numpy"], ""),
    ]
    if "c" in ratios:
        figures.append(Figure("NMPC solve / NN eval (generated C)", ratios["c"], ""))
    figures.append(
        Figure("NMPC solve / empty jitted call (sync, NumPy in/out)", ratios["floor_sync"], "")
    )
    figures += [
        Figure("NMPC solve median", median * 1e3, "", "ms"),
        Figure("NMPC solve p95", p95 * 1e3, "", "ms"),
    ]
    for key, e in ekf.items():
        name = EKF_FORMS[key]
        figures += [
            Figure(f"{name}: EKF step median", e["ekf_s"] * 1e3, "<= 5", "ms"),
            Figure(f"{name}: NMPC solve median", e["nmpc_s"] * 1e3, "<= 100", "ms"),
            Figure(
                f"{name} step (EKF + NMPC) / NN eval (jit, sync)",
                (e["ekf_s"] + e["nmpc_s"]) / pol["jit_sync"],
                "",
            ),
        ]
    return Result(
        name="online",
        title=TITLE,
        figures=figures,
        columns=["quantity", "time", "IPOPT iterations", "target"],
        rows=rows,
        notes=notes,
        data={
            **{f"policy_{k}_s": v for k, v in pol.items()},
            **{f"ratio_{k}": v for k, v in ratios.items()},
            "nmpc_median_s": median,
            "nmpc_p95_s": p95,
            "nmpc_cold_s": cold,
            "n_warm_solves": len(warm),
            **{f"{k}_ekf_step_s": e["ekf_s"] for k, e in ekf.items()},
            **{f"{k}_nmpc_s": e["nmpc_s"] for k, e in ekf.items()},
        },
    )
