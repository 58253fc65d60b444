"""The minibatch sharded over devices gives the unsharded loss and gradient (issue 6, item 7).

Two CPU devices need ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` before JAX starts, so
the comparison runs in a child process (the one the sharding benchmark uses).
"""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

from distil_jax import sharding

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def test_sharded_loss_and_grad_equal_unsharded_on_two_cpu_devices():
    from benchmarks import bench_sharding

    res = bench_sharding.run_child(quick=True)
    assert len(res["devices"]) == 2
    assert set(res["modes"]) == {"joint", "vmap"}
    for r in res["modes"].values():
        assert "batch" in r["J_sharding"]  # per-trajectory results really are split
        assert abs(r["loss_sharded"] - r["loss_single"]) <= 1e-12 * abs(r["loss_single"])
        assert r["J_max_abs_diff"] <= 1e-12
        assert r["grad_max_abs_diff"] <= 1e-10 * r["grad_max_abs"]
        assert r["grad_max_abs"] > 0
    assert res["indivisible_rejected"]  # a batch of 3 on 2 devices raises a clear ValueError


def test_shard_batch_places_leading_axis_on_the_mesh():
    mesh = sharding.batch_mesh()
    batch = (jnp.ones((4, 3)), jnp.zeros((4,)))
    out = sharding.shard_batch(batch, mesh)
    for a in out:
        assert a.sharding.spec == jax.sharding.PartitionSpec(sharding.BATCH_AXIS)
        assert a.shape[0] == 4
    rep = sharding.replicate({"w": jnp.ones(3), "n": 3}, mesh)
    assert rep["n"] == 3 and rep["w"].sharding.spec == jax.sharding.PartitionSpec()


def test_shard_batch_rejects_mismatched_leading_axes():
    with pytest.raises(ValueError, match="same leading"):
        sharding.shard_batch((jnp.ones((4, 3)), jnp.ones((2,))))
    with pytest.raises(ValueError, match="same leading"):
        sharding.shard_batch((jnp.ones((4, 3)), jnp.ones(())))


def test_batch_mesh_needs_a_device():
    with pytest.raises(ValueError, match="at least one device"):
        sharding.batch_mesh([])


def test_sharded_train_step_equals_train_step():
    import distil_jax as dj
    from distil_jax import training as tr

    col = dj.Column()
    pol = dj.MLPPolicy(col, jax.random.PRNGKey(0), names=["T5", "T21"], width=4)
    state = tr.TrainState.initial(pol, tr.make_optimizer())
    z0 = jnp.broadcast_to(col.steady_state(), (2, 50))
    batch = (z0, jnp.zeros((2, 30)), jnp.array([[1.1, 0.5, 1.0], [0.9, 0.45, 0.9]]))
    spec = tr.LossSpec(2.0)
    ref, loss_ref, _ = tr.train_step(state, col, batch, spec)
    new, loss, info = sharding.sharded_train_step(
        state, col, batch, spec, mesh=sharding.batch_mesh()
    )
    assert not bool(info["skipped"])
    assert abs(float(loss) - float(loss_ref)) <= 1e-14 * abs(float(loss_ref))
    for a, b in zip(
        jax.tree_util.tree_leaves(new.policy), jax.tree_util.tree_leaves(ref.policy), strict=True
    ):
        assert jnp.allclose(a, b, rtol=1e-12, atol=1e-15)
    assert not jnp.allclose(new.policy.W1, state.policy.W1)  # the step did update
