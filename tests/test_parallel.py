"""Data-parallel training over processes (distil_jax.parallel; training.make_step splits).

The multi-process runs are real: two worker processes on this host joined by
``jax.distributed`` (gloo over local TCP), started with :func:`distil_jax.parallel.launch`.
"""

import json
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from distil_jax import parallel
from distil_jax.cli import main

# A worker: trains κ_all briefly (2-min horizon, minibatch 4) and writes what it ended with.
WORKER = textwrap.dedent(
    """
    import json, sys
    from distil_jax import parallel
    joined = parallel.initialize()
    import jax, numpy as np
    import distil_jax as dj
    from distil_jax import training

    out, iterations, batch, ckpt, stop_at, resume = sys.argv[1:7]
    col = dj.Column()
    states = training.open_loop_states(col, jax.random.PRNGKey(3), 16)
    cfg = training.preset("all", horizon=2.0).with_overrides(
        iterations=int(iterations), batch=int(batch)
    )

    def stop(phase, i, loss):
        if i + 1 == int(stop_at):
            raise KeyboardInterrupt

    rank = jax.process_index()
    try:
        res = training.train(
            col, cfg, states, seed=1, progress=False,
            checkpoint_path=None if ckpt == "-" else ckpt, checkpoint_every=2,
            resume=resume == "1", callback=stop if int(stop_at) else None,
        )
    except ValueError as err:
        record = {"error": str(err)}
    except KeyboardInterrupt:
        record = {"stopped": True}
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


def _run(tmp_path, *args, n=2):
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    out = tmp_path / "rec"
    args = [str(a) for a in args]
    if n == 1:  # a plain process, no jax.distributed
        code = subprocess.run([sys.executable, str(script), str(out), *args]).returncode
    else:
        code = parallel.launch([str(script), str(out), *args], n)
    assert code == 0
    return [json.loads((tmp_path / f"rec.{r}.json").read_text()) for r in range(n)]


@pytest.mark.slow
def test_two_processes_train_like_one_and_resume_exactly(tmp_path):
    for d in ("one", "two", "cut"):
        (tmp_path / d).mkdir()
    one = _run(tmp_path / "one", 4, 4, "-", 0, 0, n=1)
    two = _run(tmp_path / "two", 4, 4, "-", 0, 0)
    assert [r["joined"] for r in two] == [True, True] and one[0]["joined"] is False
    assert [(r["rank"], r["n"]) for r in two] == [(0, 2), (1, 2)]
    # every process ends with the same policy, to the bit
    assert two[0]["params"] == two[1]["params"] and two[0]["loss"] == two[1]["loss"]
    assert [r["traces"] for r in two] == [1, 1] and one[0]["traces"] == 0  # traced once
    # two groups of members instead of one joint solve: equal to the solver's tolerance
    np.testing.assert_allclose(two[0]["loss"], one[0]["loss"], rtol=1e-5)
    np.testing.assert_allclose(two[0]["params"], one[0]["params"], rtol=1e-5, atol=1e-6)
    assert two[0]["params"] != one[0]["params"]  # (not the same computation)

    # killed after the checkpoint at iteration 2, resumed: bit-identical to the uninterrupted run
    ckpt = tmp_path / "cut" / "run.ckpt"
    stopped = _run(tmp_path / "cut", 4, 4, ckpt, 3, 0)
    assert all(r.get("stopped") for r in stopped) and ckpt.exists()
    resumed = _run(tmp_path / "cut", 4, 4, ckpt, 0, 1)
    assert resumed[0]["params"] == two[0]["params"] == resumed[1]["params"]
    assert resumed[0]["loss"] == two[0]["loss"]


# A worker: one step whose minibatch has a NaN initial state in process 1's share only, then
# a clean step; writes what each step did.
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
    clean = tr.make_training_data(col, config, tr.open_loop_states(col, jax.random.PRNGKey(11), 8))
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
def test_a_failed_member_in_one_share_skips_the_step_on_every_process(tmp_path):
    script = tmp_path / "nan_worker.py"
    script.write_text(NAN_WORKER)
    assert parallel.launch([str(script), str(tmp_path / "rec")], 2) == 0
    recs = [json.loads((tmp_path / f"rec.{r}.json").read_text()) for r in range(2)]
    for r in recs:
        assert r["skipped"] == [True, False]  # the bad step is skipped, the next one is not
        assert r["ok"] == [True, False]  # per member, in minibatch order (process 1's failed)
        assert r["unchanged"] and r["updated"]
        assert r["counters"] == [1, 1]
    assert recs[0]["params"] == recs[1]["params"]


def test_minibatch_must_split_equally_between_processes(tmp_path):
    recs = _run(tmp_path, 2, 3, "-", 0, 0)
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


@pytest.mark.slow
def test_cli_train_on_two_processes_saves_one_policy(tmp_path, capfd):
    from distil_jax.policy_io import load_policy

    out = tmp_path / "p"
    argv = ["train", "--preset", "all", "--out", str(out), "--iterations", "2", "--batch", "4"]
    argv += ["--horizon", "2", "--processes", "2", "--no-progress"]
    assert main(argv) == 0
    lines = [ln for ln in capfd.readouterr().out.splitlines() if ln.startswith("{")]
    assert len(lines) == 1  # one summary: process 0's
    summary = json.loads(lines[0])
    assert summary["iterations"] == 2 and summary["n_skipped"] == 0
    meta = json.loads((tmp_path / "p.json").read_text())
    assert meta["extra"]["processes"] == 2
    load_policy(str(out))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.ckpt", "p.eqx", "p.json"]
