"""Item 1 — one closed-loop training step: distil_jax vs PyTorch + torchdiffeq.

distil_jax: :func:`distil_jax.training.make_step` as training runs it (κ_all: 30→30→2 policy,
noise, disturbance levels; 20-minute horizon; the default solver, Bosh3 + PID rtol 1e-6 / atol
1e-8; ``RecursiveCheckpointAdjoint``; sampling, loss, gradient and guarded RMSProp update in one
jitted call), minibatch 1 and 64.

Baseline: :mod:`benchmarks._torch_baseline` — the same closed loop (same equations through a torch
ops adapter, same policy and initial weights, same noise, same stage cost) integrated with
torchdiffeq's ``dopri5`` (the baseline the issue names) at the same tolerances, backpropagation
through the solver, RMSProp with the same hyper-parameters, on *the very samples* the distil_jax
step draws. The two are run alternately, step for step from the same initial policy, so the
per-step losses can be compared (they agree to the solvers' tolerance). For reference the same
torch loop is also timed with torchdiffeq's ``bosh3``, the 3(2) pair distil_jax uses, so the ratio
can be read apart from the solver choice (no target on that one).

The whole comparison runs twice: in this process (all cores) and in a child process restricted to
one core (``run_in_child(..., cores=1)``, what ``taskset -c 0`` does), where XLA's thread pool has
one thread. The target figures are reported for both.
"""

from __future__ import annotations

import os
import time

import jax
import numpy as np

from benchmarks import Figure, Result, Timing, run_in_child, training_setup

ITEM = 1
TITLE = "Closed-loop gradient step (20-min horizon): distil_jax vs PyTorch + torchdiffeq"

TARGETS = {1: ">= 100", 64: ">= 20"}


def _sizes(quick: bool) -> tuple[float, int, dict]:
    """Horizon (min), timed steps after the first, and the set-up's arguments."""
    if quick:
        return 2.0, 1, {"horizon": 2.0, "n_states": 8, "initial_states": "equimolar"}
    return 20.0, 9, {"horizon": 20.0, "n_states": 64, "initial_states": "open_loop"}


def _compare(quick: bool) -> dict:
    """Both sides, alternately, for each minibatch size: table rows, ratios and raw data."""
    import torch

    from benchmarks import _torch_baseline as tb
    from benchmarks import process_info

    horizon, repeats, setup_args = _sizes(quick)
    batches = (2,) if quick else (1, 64)
    rows, ratios, data = [], {}, {}
    cores = process_info()["cores"]
    for batch in batches:
        setup = training_setup(**setup_args)
        loops = {m: tb.TorchClosedLoop(setup.column, setup.policy) for m in ("dopri5", "bosh3")}
        steps_torch = {
            m: tb.make_step(loop, learning_rate=setup.config.learning_rate, decay=0.9, eps=1e-8)
            for m, loop in loops.items()
        }
        loop = loops["dopri5"]
        rtol, atol = setup.config.solver.rtol, setup.config.solver.atol
        jax_times, torch_times, diffs, evals = [], [], [], []
        b3_times, b3_diffs = [], []
        for i in range(repeats + 1):
            key = jax.random.fold_in(jax.random.PRNGKey(100 + batch), i)
            z0s, noises, ds = (np.asarray(a) for a in setup.samples(key, batch))
            start = time.perf_counter()
            loss_jax, info = setup.step(key, batch)
            jax_times.append(time.perf_counter() - start)
            loop.n_evals = 0
            start = time.perf_counter()
            loss_torch = steps_torch["dopri5"](z0s.T, ds.T, noises.T, horizon, rtol=rtol, atol=atol)
            torch_times.append(time.perf_counter() - start)
            evals.append(loop.n_evals)
            diffs.append(abs(loss_torch - loss_jax) / abs(loss_jax))
            start = time.perf_counter()
            loss_b3 = steps_torch["bosh3"](
                z0s.T, ds.T, noises.T, horizon, rtol=rtol, atol=atol, method="bosh3"
            )
            b3_times.append(time.perf_counter() - start)
            b3_diffs.append(abs(loss_b3 - loss_jax) / abs(loss_jax))
            if bool(info["skipped"]):
                raise RuntimeError(f"distil_jax training step {i} at batch {batch} was skipped")
        tj, tt = Timing(jax_times[0], jax_times[1:]), Timing(torch_times[0], torch_times[1:])
        tb3 = Timing(b3_times[0], b3_times[1:])
        ratio = tt.median / tj.median
        rows.append(
            [
                f"batch {batch}",
                str(cores),
                f"{tj.median * 1e3:.1f}",
                f"{tj.compile:.1f}",
                f"{tt.median * 1e3:.0f}",
                f"{np.median(evals[1:]) / 6:.0f}",
                f"{ratio:.1f}",
                TARGETS.get(batch, ""),
                f"{max(diffs):.1e}",
                f"{tb3.median * 1e3:.0f}",
                f"{tb3.median / tj.median:.1f}",
            ]
        )
        ratios[batch] = ratio
        data[f"batch_{batch}"] = {
            "distil_jax": tj.as_dict(),
            "torch": tt.as_dict(),
            "ratio": ratio,
            "torch_bosh3": tb3.as_dict(),
            "ratio_bosh3": tb3.median / tj.median,
            "loss_rel_diff_bosh3": b3_diffs,
            "loss_rel_diff": diffs,
            "torch_rhs_evals": evals,
        }
    return {
        "rows": rows,
        "ratios": ratios,
        "data": data,
        "cores": cores,
        "torch_threads": torch.get_num_threads(),
        "horizon": horizon,
        "rtol": rtol,
        "atol": atol,
        "repeats": repeats,
    }


def _data_parallel_worker(quick: bool, out: str) -> None:
    """One of the processes of :func:`_data_parallel` (started by ``parallel.launch``)."""
    import json

    from distil_jax import parallel

    parallel.initialize()  # before any JAX work; pins this process to its own core
    import torch
    from jax.experimental import multihost_utils

    from benchmarks import _torch_baseline as tb
    from distil_jax import training

    torch.set_num_threads(1)
    horizon, repeats, setup_args = _sizes(quick)
    batch = 4 if quick else 64
    n, rank = jax.process_count(), jax.process_index()
    setup = training_setup(**setup_args)
    loop = tb.TorchClosedLoop(setup.column, setup.policy)
    torch_step = tb.make_step(loop, learning_rate=setup.config.learning_rate, decay=0.9, eps=1e-8)
    rtol, atol, c = setup.config.solver.rtol, setup.config.solver.atol, setup.config
    spec = training.LossSpec(horizon, c.l1, c.l2_mix, setup.options)
    share = slice(rank * batch // n, (rank + 1) * batch // n)
    jax_times, torch_times, diffs = [], [], []
    for i in range(repeats + 1):
        key = jax.random.fold_in(jax.random.PRNGKey(100 + batch), i)
        multihost_utils.sync_global_devices(f"jax {i}")
        start = time.perf_counter()
        state, loss, info = training.make_step(  # split: 2 processes
            setup.state, setup.column, setup.data, key, batch, spec
        )
        jax.block_until_ready((state, loss))
        jax_times.append(time.perf_counter() - start)
        setup.state = state
        if bool(info["skipped"]):
            raise RuntimeError(f"data-parallel step {i} was skipped")
        z0s, noises, ds = (np.asarray(a)[share] for a in setup.samples(key, batch))
        multihost_utils.sync_global_devices(f"torch {i}")
        start = time.perf_counter()
        loss_t = torch_step(z0s.T, ds.T, noises.T, horizon, rtol=rtol, atol=atol)
        mine = time.perf_counter() - start
        # torch's data-parallel step ends with the slower process (its gradient exchange is
        # not done, nor counted: in torch's favour)
        times, losses = multihost_utils.process_allgather(np.array([mine, loss_t])).T
        torch_times.append(float(np.max(times)))
        diffs.append(abs(float(np.mean(losses)) - float(loss)) / abs(float(loss)))
    if rank == 0:
        with open(out, "w") as f:
            json.dump(
                {"jax": jax_times, "torch": torch_times, "diffs": diffs, "n": n, "batch": batch}, f
            )


def _data_parallel(quick: bool) -> dict:
    """Minibatch 64 split over 2 processes of one core each, both sides (see run's notes)."""
    import json
    import tempfile

    from distil_jax import parallel

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "dp.json")
        code = (
            f"import sys; sys.path.insert(0, {root!r})\n"
            "from benchmarks.bench_gradient import _data_parallel_worker\n"
            f"_data_parallel_worker({quick!r}, {out!r})\n"
        )
        if parallel.launch(["-c", code], 2) != 0:
            raise RuntimeError("the data-parallel gradient benchmark's workers failed")
        with open(out) as f:
            r = json.load(f)
    tj, tt = Timing(r["jax"][0], r["jax"][1:]), Timing(r["torch"][0], r["torch"][1:])
    ratio = tt.median / tj.median
    row = [f"batch {r['batch']}", f"{r['n']} × 1 (processes)", f"{tj.median * 1e3:.1f}",
           f"{tj.compile:.1f}", f"{tt.median * 1e3:.0f}", "", f"{ratio:.1f}",
           TARGETS.get(r["batch"], ""), f"{r['diffs'][0]:.1e}", "", ""]  # fmt: skip
    return {
        "distil_jax": tj.as_dict(),
        "torch": tt.as_dict(),
        "ratio": ratio,
        "loss_rel_diff": r["diffs"],
        "processes": r["n"],
        "batch": r["batch"],
        "row": row,
    }


def run(quick: bool = False) -> Result:
    full = _compare(quick)
    runs = [full]
    dp = None
    if hasattr(os, "sched_setaffinity") and full["cores"] > 1:
        runs.append(run_in_child("benchmarks.bench_gradient:_compare", {"quick": quick}, cores=1))
        dp = _data_parallel(quick)
    rows, figures = [], []
    for r in runs:
        rows += r["rows"]
        where = "" if r is full else f", process on {r['cores']} core"
        for batch, ratio in r["ratios"].items():
            figures.append(
                Figure(
                    f"torchdiffeq / distil_jax, batch {batch}{where}",
                    ratio,
                    TARGETS.get(int(batch), ""),
                )
            )
    if dp is not None:
        rows.append(dp.pop("row"))
        figures.append(
            Figure(
                f"torchdiffeq / distil_jax, batch {dp['batch']}, both data-parallel over "
                f"{dp['processes']} one-core processes",
                dp["ratio"],
                TARGETS.get(dp["batch"], ""),
            )
        )
    horizon, rtol, atol, repeats = (full[k] for k in ("horizon", "rtol", "atol", "repeats"))
    notes = [
        f"Horizon {horizon} min, rtol {rtol}, atol {atol}; medians of {repeats} steps after a "
        "first (compile / warm-up) step; each step draws new samples, the same for both sides.",
        "Both integrate the batch as one ODE (one step size for all members; distil_jax's default "
        "batching='joint' accepts a step only if every member meets the tolerances). "
        "'torch steps' = rhs evaluations / 6.",
        f"torch threads: {full['torch_threads']} (all cores) / "
        + " / ".join(str(r["torch_threads"]) for r in runs[1:])
        + " (one core).",
        "'cores': the CPU cores the process may use. The one-core rows are the same comparison "
        "re-run in a child process restricted to one core (sched_setaffinity, as `taskset -c 0` "
        "does), so that XLA sizes its thread pool to 1 and its many small kernels need no "
        "hand-over between threads; torch's time hardly depends on it.",
        "The 'processes' row: the minibatch split over 2 processes of one core each, both "
        "sides. distil_jax: distil_jax.training.make_step under jax.distributed (each process "
        "one joint solve of its 32 members, the gradients gathered and averaged, the same "
        "update on both; what `distil-jax train --processes 2` runs), timed in process 0. "
        "torch: each process the torch step on its 32 members with 1 thread, side by side; its "
        "time is the slower process's, without any gradient exchange (in torch's favour). "
        "'loss rel. diff' there: the first step's, the mean of torch's two losses against "
        "distil_jax's (the torch processes then update their own parameters apart).",
    ]
    return Result(
        name="gradient",
        title=TITLE,
        figures=figures,
        columns=[
            "minibatch",
            "cores",
            "distil_jax (ms)",
            "distil_jax compile (s)",
            "torch (ms)",
            "torch steps",
            "ratio",
            "target",
            "loss rel. diff",
            "torch bosh3 (ms)",
            "ratio vs bosh3",
        ],
        rows=rows,
        notes=notes,
        data={
            "all_cores": full,
            **({"one_core": runs[1]} if len(runs) > 1 else {}),
            **({"data_parallel": dp} if dp is not None else {}),
        },
    )
