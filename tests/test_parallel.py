"""Data-parallel training over processes (distil_jax.parallel; training.make_step splits).

The multi-process runs are real: two worker processes on this host joined by
``jax.distributed`` (gloo over local TCP), started with :func:`distil_jax.parallel.launch`; so are
the launchers killed to check that their workers die with them (issue 21, item 4). The
initial states are computed once here and handed to every worker as a file (``states``), so that
no worker compiles the steady-state and open-loop solves that make them.
"""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from _processes import REPO, python_process, wait_for

from distil_jax import parallel
from distil_jax.cli import main


@pytest.fixture(scope="module")
def states(tmp_path_factory):
    """16 open-loop states of the column in a ``.npz`` (its array ``initial_states``, as
    ``--region`` reads it), made once for every worker of this module."""
    import jax

    import distil_jax as dj
    from distil_jax import training

    path = tmp_path_factory.mktemp("parallel") / "states.npz"
    z = training.open_loop_states(dj.Column(), jax.random.PRNGKey(3), 16)
    np.savez(path, initial_states=np.asarray(z))
    return path


# A worker: trains κ_all briefly (2-min horizon) from the states in the file argv[4] and writes
# what it ended with. The CLI test below resumes a killed `train --processes 2` of these settings.
WORKER = textwrap.dedent(
    """
    import json, sys
    from distil_jax import parallel
    joined = parallel.initialize()
    import jax, numpy as np
    import distil_jax as dj
    from distil_jax import training

    out, iterations, batch, states = sys.argv[1:5]
    col = dj.Column()
    states = jax.numpy.asarray(np.load(states)["initial_states"])
    cfg = training.preset("all", horizon=2.0).with_overrides(
        iterations=int(iterations), batch=int(batch)
    )
    rank = jax.process_index()
    try:
        res = training.train(col, cfg, states, seed=1, progress=False)
    except ValueError as err:
        record = {"error": str(err)}
    else:
        leaves = jax.tree_util.tree_leaves(res.policy)
        record = {
            "params": np.concatenate([np.ravel(np.asarray(a)) for a in leaves]).tolist(),
            "loss": res.history["loss"].tolist(),
            "traces": training._TRACE_COUNT["data_parallel_step"],
        }
    record.update(joined=joined, rank=rank, n=jax.process_count())
    with open(f"{out}.{rank}.json", "w") as f:
        json.dump(record, f)
    """
)
ITERATIONS, BATCH = 4, 4


def _run(tmp_path, states, *args, n=2):
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    out = tmp_path / "rec"
    args = [str(a) for a in (*args, states)]
    if n == 1:  # a plain process, no jax.distributed
        code = subprocess.run([sys.executable, str(script), str(out), *args]).returncode
    else:
        code = parallel.launch([str(script), str(out), *args], n)
    assert code == 0
    return [json.loads((tmp_path / f"rec.{r}.json").read_text()) for r in range(n)]


# The tests of the uninterrupted two-process run share it: on one pytest-xdist worker
# (--dist loadgroup), so that it is run once.
ON_THE_TWO_PROCESS_RUN = pytest.mark.xdist_group("two_process_run")


@pytest.fixture(scope="module")
def two_processes(tmp_path_factory, states):
    """The records of the two processes of an uninterrupted data-parallel training."""
    return _run(tmp_path_factory.mktemp("two"), states, ITERATIONS, BATCH)


@pytest.mark.slow
@ON_THE_TWO_PROCESS_RUN
def test_two_processes_train_like_one(tmp_path, states, two_processes):
    one = _run(tmp_path, states, ITERATIONS, BATCH, n=1)
    two = two_processes
    assert [r["joined"] for r in two] == [True, True] and one[0]["joined"] is False
    assert [(r["rank"], r["n"]) for r in two] == [(0, 2), (1, 2)]
    # every process ends with the same policy, to the bit
    assert two[0]["params"] == two[1]["params"] and two[0]["loss"] == two[1]["loss"]
    assert [r["traces"] for r in two] == [1, 1] and one[0]["traces"] == 0  # traced once
    # two groups of members instead of one joint solve: equal to the solver's tolerance
    np.testing.assert_allclose(two[0]["loss"], one[0]["loss"], rtol=1e-5)
    np.testing.assert_allclose(two[0]["params"], one[0]["params"], rtol=1e-5, atol=1e-6)
    assert two[0]["params"] != one[0]["params"]  # (not the same computation)


# A worker: one step whose minibatch (from 8 of the states in the file argv[2]) has a NaN
# initial state in process 1's share only, then a clean step; writes what each step did.
NAN_WORKER = textwrap.dedent(
    """
    import json, sys
    from distil_jax import parallel
    parallel.initialize()
    import equinox as eqx, jax, jax.numpy as jnp, numpy as np, optax
    import distil_jax as dj
    from distil_jax import training as tr

    col = dj.Column()
    config = tr.preset("all", horizon=0.5)
    states = jnp.asarray(np.load(sys.argv[2])["initial_states"][:8])
    clean = tr.make_training_data(col, config, states)
    poisoned = eqx.tree_at(
        lambda d: d.initial_states, clean, clean.initial_states.at[4:, 3].set(jnp.nan)
    )
    state0 = tr.TrainState.initial(tr.initial_policy(col, config, 0), tr.make_optimizer(config))
    # a key whose two draws put a clean state first (process 0) and a NaN one second (process 1)
    for k in range(100):
        key = jax.random.PRNGKey(k)
        rows = np.isnan(np.asarray(tr.sample_batch(key, poisoned, 2)[0][:, 3]))
        if not rows[0] and rows[1]:
            break
    step = lambda st, data, key: tr.make_step(st, col, data, key, 2, tr.LossSpec(0.5))
    state1, loss1, info1 = step(state0, poisoned, key)
    state2, loss2, info2 = step(state1, clean, key)
    same = lambda a, b: all(
        np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(a),
                                             jax.tree_util.tree_leaves(b))
    )
    flat = lambda st: np.concatenate(
        [np.ravel(np.asarray(a)) for a in jax.tree_util.tree_leaves(st.policy)]
    ).tolist()
    record = {
        "skipped": [bool(info1["skipped"]), bool(info2["skipped"])],
        "ok": np.asarray(info1["ok"]).tolist(),
        "unchanged": same(
            (state1.policy, optax.tree_utils.tree_get(state1.opt_state, "nu")),
            (state0.policy, optax.tree_utils.tree_get(state0.opt_state, "nu")),
        ),
        "counters": [int(state2.n_skipped), int(state2.n_failed_trajectories)],
        "updated": not same(state2.policy, state0.policy),
        "params": flat(state2),
    }
    with open(sys.argv[1] + f".{jax.process_index()}.json", "w") as f:
        json.dump(record, f)
    """
)


@pytest.mark.slow
def test_a_failed_member_in_one_share_skips_the_step_on_every_process(tmp_path, states):
    script = tmp_path / "nan_worker.py"
    script.write_text(NAN_WORKER)
    assert parallel.launch([str(script), str(tmp_path / "rec"), str(states)], 2) == 0
    recs = [json.loads((tmp_path / f"rec.{r}.json").read_text()) for r in range(2)]
    for r in recs:
        assert r["skipped"] == [True, False]  # the bad step is skipped, the next one is not
        assert r["ok"] == [True, False]  # per member, in minibatch order (process 1's failed)
        assert r["unchanged"] and r["updated"]
        assert r["counters"] == [1, 1]
    assert recs[0]["params"] == recs[1]["params"]


def test_minibatch_must_split_equally_between_processes(tmp_path, states):
    recs = _run(tmp_path, states, 2, 3)
    for r in recs:
        assert "minibatch size(s) [3] are not multiples of the 2 processes" in r["error"]


def test_launch_ends_the_others_when_one_worker_fails(tmp_path):
    script = tmp_path / "w.py"
    script.write_text(
        "import os, sys, time\n"
        f"if os.environ[{parallel.ENV_PROCESS_ID!r}] == '1':\n"
        "    sys.exit(3)\n"
        "time.sleep(120)\n"
    )
    start = time.monotonic()
    assert parallel.launch([str(script)], 2) == 3
    assert time.monotonic() - start < 60


def test_initialize_checks_its_arguments_and_is_a_no_op_alone(monkeypatch):
    for var in (parallel.ENV_NUM_PROCESSES, parallel.ENV_PROCESS_ID, parallel.ENV_COORDINATOR):
        monkeypatch.delenv(var, raising=False)
    assert parallel.initialize() is False
    with pytest.raises(ValueError, match="num_processes must be a positive integer"):
        parallel.initialize(0, 0, "127.0.0.1:1")
    with pytest.raises(ValueError, match=r"process_id must be in \[0, 2\)"):
        parallel.initialize(2, 2, "127.0.0.1:1")
    with pytest.raises(ValueError, match="coordinator must be 'host:port'"):
        parallel.initialize(2, 0, "localhost")
    with pytest.raises(ValueError, match="num_processes must be a positive integer"):
        parallel.launch(["x.py"], 0)


def test_cli_processes_bad_values_fail_before_any_launch(tmp_path, capsys):
    out = tmp_path / "p"
    argv = ["train", "--preset", "all", "--out", str(out), "--iterations", "2"]
    assert main([*argv, "--batch", "3", "--processes", "2"]) == 2
    assert "minibatch size(s) [3] are not multiples of the 2" in capsys.readouterr().err
    assert main([*argv, "--processes", "0"]) == 2
    assert "--processes must be a positive integer" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


# ----------------------------------------------------------------------------------------------
# The workers die with their launcher and never write after it (issue 21, item 4).


def _gone(pid: int, timeout: float) -> bool:
    """Whether process ``pid`` has ended (or is a zombie) within ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] == "Z":
                    return True
        except FileNotFoundError:
            return True
        time.sleep(0.05)
    return False


# A launcher that starts one worker (argv[2] run as Python code, argv[3:] its arguments).
LAUNCHER = """
    import subprocess, sys, time
    worker = subprocess.Popen([sys.executable, "-c", sys.argv[2], *sys.argv[3:]])
    open(sys.argv[1], "w").write(str(worker.pid))
    time.sleep(600)
"""


def test_a_worker_is_killed_by_the_kernel_with_its_launcher(tmp_path):
    worker = """
        import ctypes, os, sys, time
        from distil_jax import parallel
        parallel.die_with_launcher(os.getppid())
        sig = ctypes.c_int()
        ctypes.CDLL(None).prctl(2, ctypes.byref(sig))  # PR_GET_PDEATHSIG
        open(sys.argv[1], "w").write(str(sig.value))
        time.sleep(600)
    """
    ready = tmp_path / "ready"
    launcher = python_process(LAUNCHER, tmp_path / "pid", textwrap.dedent(worker), ready)
    wait_for(ready, launcher)
    assert ready.read_text() == str(int(signal.SIGKILL))
    worker_pid = int((tmp_path / "pid").read_text())
    launcher.kill()
    launcher.wait()
    assert _gone(worker_pid, timeout=5.0)


def test_an_orphaned_worker_writes_nothing_and_ends_itself(tmp_path):
    # Without the kernel's signal (other systems): the commit check and the watcher thread.
    worker = python_process(
        """
        import os, sys, time
        from distil_jax import _io, parallel
        parallel.die_with_launcher(os.getppid(), parent_death_signal=False)
        _io.atomic_write(sys.argv[1], "before\\n")
        os.getppid = lambda: 1  # adopted: the launcher has ended
        try:
            _io.atomic_write(sys.argv[1], "after\\n")
        except RuntimeError as err:
            print(err, flush=True)
        time.sleep(600)
        """,
        tmp_path / "out.txt",
    )
    out, _ = worker.communicate(timeout=120)
    assert worker.returncode == -signal.SIGKILL  # by the watcher, within its period
    assert "data-parallel worker has ended;" in out and "out.txt is not written" in out
    assert (tmp_path / "out.txt").read_text() == "before\n"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]  # no temporary file left


# Loaded at start-up by every process of the first run below (PYTHONPATH): worker 0 commits its
# first checkpoint, then stops inside the commit of the second until it is killed.
HOLD_AT_SECOND_CHECKPOINT = """
import os, time
if os.environ.get("DISTIL_JAX_PROCESS_ID") == "0":
    from distil_jax import _io

    commits = []

    def hold(path):
        if path.endswith(".ckpt"):
            commits.append(path)
            if len(commits) == 2:
                open(os.environ["HOLD_MARKER"], "w").close()
                time.sleep(600)

    _io.add_commit_check(hold)
"""


@pytest.mark.slow
@ON_THE_TWO_PROCESS_RUN
def test_cli_train_on_two_processes_dies_with_its_launcher_and_resumes_exactly(
    tmp_path, capfd, states, two_processes
):
    import jax

    from distil_jax.policy_io import load_policy
    from distil_jax.training import checkpoint_progress

    hooks, run, marker = tmp_path / "hooks", tmp_path / "run", tmp_path / "holding"
    hooks.mkdir()
    run.mkdir()
    (hooks / "sitecustomize.py").write_text(HOLD_AT_SECOND_CHECKPOINT)
    # The settings of the two-process run (WORKER): the resumed run must end with its policy.
    argv = ["train", "--preset", "all", "--out", str(run / "p"), "--iterations", str(ITERATIONS)]
    argv += ["--batch", str(BATCH), "--horizon", "2", "--seed", "1", "--checkpoint-every", "1"]
    argv += ["--no-progress", "--processes", "2", "--region", str(states)]
    launcher = subprocess.Popen(
        [sys.executable, "-m", "distil_jax.cli", *argv],
        env=dict(os.environ, PYTHONPATH=f"{hooks}{os.pathsep}{REPO}", HOLD_MARKER=str(marker)),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    wait_for(marker, launcher, timeout=900)  # worker 0 is inside its second checkpoint write
    with open(f"/proc/{launcher.pid}/task/{launcher.pid}/children") as f:
        workers = [int(c) for c in f.read().split()]
    assert len(workers) == 2
    launcher.kill()
    launcher.wait()
    assert all(_gone(w, timeout=5.0) for w in workers)
    time.sleep(1.0)  # nothing written after the launcher's end: the first checkpoint only
    assert sorted(p.name for p in run.iterdir() if not p.name.startswith(".")) == [
        "p.ckpt",
        "p.lock",  # left by the killed launcher; the system released its lock
    ]
    assert checkpoint_progress(str(run / "p.ckpt")) == (1, ITERATIONS)
    capfd.readouterr()

    assert main([*argv, "--resume"]) == 0
    lines = [ln for ln in capfd.readouterr().out.splitlines() if ln.startswith("{")]
    assert len(lines) == 1  # one summary: process 0's
    summary = json.loads(lines[0])
    assert summary["iterations"] == ITERATIONS and summary["n_skipped"] == 0
    meta = json.loads((run / "p.json").read_text())
    assert meta["extra"]["processes"] == 2
    # Resumed from the first checkpoint: the uninterrupted run's policy, to the bit.
    policy, _ = load_policy(str(run / "p"))
    leaves = jax.tree_util.tree_leaves(policy)
    params = np.concatenate([np.ravel(np.asarray(a)) for a in leaves]).tolist()
    assert params == two_processes[0]["params"]
    assert sorted(p.name for p in run.iterdir() if not p.name.startswith(".")) == [
        "p.ckpt",
        "p.eqx",
        "p.json",
    ]
