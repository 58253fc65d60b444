"""Training: presets, the jitted step, skipping bad steps, elastic net + retrain, resume."""

import dataclasses
import glob
import io
import json
import math
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from distil_jax import training as tr
from distil_jax.errors import SolverFailure, UserInputError
from distil_jax.measurements import select_measurements
from distil_jax.policy import AbstractPolicy, MLPPolicy
from distil_jax.training import checkpoint
from distil_jax.training.loop import _phase_key


@pytest.fixture(scope="module")
def states(column):
    return tr.open_loop_states(column, jax.random.PRNGKey(11), 8)


def _leaves_equal(a, b) -> bool:
    la = jax.tree_util.tree_leaves(eqx.filter(a, eqx.is_array))
    lb = jax.tree_util.tree_leaves(eqx.filter(b, eqx.is_array))
    return len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb, strict=True))


def _step_args(column, config, states, noise_set=None):
    data = tr.make_training_data(column, config, states, noise_set)
    pol = tr.initial_policy(column, config, 0)
    return data, tr.TrainState.initial(pol, tr.make_optimizer(config))


def _step(state, column, data, key, horizon=0.5):
    """One training step at batch 2, no penalty (as :func:`tr.train` calls it)."""
    return tr.make_step(state, column, data, key, 2, tr.LossSpec(horizon))


def test_presets_follow_spec():
    assert tr.preset("all").names is None and tr.preset("all").noise
    assert not tr.preset("all_nonoise").noise
    reg = tr.preset("reg")
    assert (reg.l1, reg.l2_mix, reg.select_threshold) == (0.01, 0.99, 1e-3)
    sel = tr.preset("sel")
    assert sel.names == ("T5", "T10", "T16", "T21") and sel.width == 150
    assert tr.preset("all").schedule == ((2000, 1), (750, 2))
    assert tr.preset("all").iterations == 2750
    assert tr.preset("all").horizon == 20.0
    cfg = tr.preset("all").with_overrides(iterations=10, batch=4)
    assert cfg.schedule == ((10, 4),)
    assert tr.TrainingConfig.from_json(reg.to_json()) == reg


def test_the_config_records_the_solver_options_of_the_run():
    import diffrax

    from distil_jax.closed_loop import SolverOptions

    opts = SolverOptions(solver=diffrax.Tsit5(), rtol=1e-7, batching="vmap")
    cfg = tr.preset("all", solver=opts)
    saved = json.loads(json.dumps(cfg.to_json()))
    assert saved["solver"]["solver"] == "Tsit5" and saved["solver"]["rtol"] == 1e-7
    assert "rtol" not in saved  # one place for the tolerances
    assert tr.TrainingConfig.from_json(saved) == cfg
    assert tr.LossSpec.of(cfg).solver == opts
    # A config saved with top-level tolerances (before SolverOptions was recorded) still reads.
    del saved["solver"]
    saved.update(rtol=1e-5, atol=1e-9)
    assert tr.TrainingConfig.from_json(saved).solver == SolverOptions(rtol=1e-5, atol=1e-9)
    with pytest.raises(ValueError, match="solver must be a SolverOptions"):
        tr.TrainingConfig(solver=diffrax.Tsit5())


def test_jitted_step_does_not_retrace(column, states):
    config = tr.preset("all", horizon=0.5)
    data, state = _step_args(column, config, states)
    before = tr._TRACE_COUNT["make_step"]
    state, loss, info = _step(state, column, data, jax.random.PRNGKey(0))
    first = tr._TRACE_COUNT["make_step"]
    key9 = jax.random.PRNGKey(9)
    # At most one trace (none if an earlier test in this session compiled the same step).
    assert first - before <= 1
    for i in range(1, 3):
        state, loss, info = _step(state, column, data, jax.random.PRNGKey(i))
        assert np.isfinite(float(loss)) and not bool(info["skipped"])
    assert tr._TRACE_COUNT["make_step"] == first
    # Another run with the same config (a new state, its optimiser) hits the same cache.
    _step(tr.TrainState.initial(state.policy, tr.make_optimizer(config)), column, data, key9)
    # ... and so does a penalty (λ1 is traced).
    tr.make_step(state, column, data, key9, 2, tr.LossSpec(0.5, l1=0.01))
    assert tr._TRACE_COUNT["make_step"] == first
    # The counter does see a retrace: a new static horizon compiles once, then is cached too.
    for i in range(2):
        _step(state, column, data, jax.random.PRNGKey(i), horizon=0.375)
    assert tr._TRACE_COUNT["make_step"] == first + 1


@pytest.mark.parametrize("name", ["all", "all_nonoise", "sel", "reg"])
def test_short_training_lowers_the_loss(column, states, name):
    config = tr.preset(name, horizon=0.5, schedule=((12, 2),), learning_rate=1e-2)
    res = tr.train(column, config, states, seed=3, progress=False)
    data = tr.make_training_data(column, config, states)
    z0s, noises, ds = tr.sample_batch(jax.random.PRNGKey(123), data, 6)
    before = tr.evaluate(column, res.initial_policy, z0s, noises, ds, 0.5)
    after = tr.evaluate(column, res.policy, z0s, noises, ds, 0.5)
    assert float(after) < float(before)
    n_phases = 2 if name == "reg" else 1
    assert res.history["loss"].shape == (12 * n_phases,) and res.n_skipped == 0
    if name == "sel":
        assert res.policy.measurement_names == ("T5", "T10", "T16", "T21")
        assert res.policy.W0.shape == (150, 4)
    if name == "all_nonoise":
        assert data.noise_set is None
        np.testing.assert_array_equal(data.noise_model.std, 0.0)
        np.testing.assert_array_equal(data.noise_model.bound, 0.0)
        np.testing.assert_array_equal(noises, 0.0)
    else:
        assert float(jnp.abs(noises).max()) > 0
    if name == "reg":
        assert res.penalised_policy is not None
        assert set(res.selected_names) <= set(column.measurement_names)


def test_nonoise_preset_ignores_a_given_noise_set(column, states):
    config = tr.preset("all_nonoise")
    data = tr.make_training_data(column, config, states, noise_set=np.ones((5, 30)))
    _, noises, _ = tr.sample_batch(jax.random.PRNGKey(0), data, 4)
    np.testing.assert_array_equal(noises, 0.0)
    data = tr.make_training_data(column, tr.preset("all"), states, noise_set=np.ones((5, 30)))
    _, noises, ds = tr.sample_batch(jax.random.PRNGKey(0), data, 4)
    np.testing.assert_array_equal(noises, 1.0)
    levels = np.asarray(tr.disturbance_levels(column))
    for j in range(3):
        assert np.all(np.isin(np.asarray(ds[:, j]), levels[:, j]))


@pytest.mark.slow
def test_elastic_net_removes_inputs_and_retrain_keeps_them_out(column, states):
    """Large λ1 drives the small H entries to (oscillate about) zero; they are dropped.

    The RMSProp step is about lr per iteration once the L1 term dominates, so |H| of a removed
    entry ends of the order of lr; the threshold is set to match (SPEC's 0.001 goes with the
    paper's lr = 0.001 over thousands of iterations).
    """
    start = MLPPolicy(column, jax.random.PRNGKey(5))
    H0 = jnp.where(jnp.arange(30) % 3 == 0, 3.0, 0.3)  # 10 large, 20 small gains
    start = eqx.tree_at(lambda p: p.H, start, H0)
    config = tr.preset(
        "reg", horizon=0.5, schedule=((12, 2),), learning_rate=0.1, l1=1.0, select_threshold=0.3
    )
    res = tr.train(column, config, states, seed=0, progress=False, policy=start)
    H_pen = np.abs(np.asarray(res.penalised_policy.H))
    kept = np.flatnonzero(H_pen >= 0.3)
    np.testing.assert_array_equal(kept, np.arange(0, 30, 3))
    assert np.all(H_pen[np.arange(30) % 3 != 0] < 0.3)
    names = tuple(column.measurement_names[i] for i in kept)
    assert res.selected_names == names == res.policy.measurement_names
    # The retrain start: initial weights on the kept inputs, the trained H entries.
    restart = tr.restrict(start, res.penalised_policy, column, list(kept))
    np.testing.assert_array_equal(restart.W0, start.W0[:, kept])
    np.testing.assert_array_equal(restart.H, res.penalised_policy.H[kept])
    # ... which is the full policy with zero H on the dropped entries.
    zeroed = eqx.tree_at(
        lambda p: (p.H, p.W0, p.b0, p.W1, p.b1),
        start,
        (
            jnp.where(jnp.arange(30) % 3 == 0, res.penalised_policy.H, 0.0),
            start.W0,
            start.b0,
            start.W1,
            start.b1,
        ),
    )
    y = column.measurements(states[0], column.d_nominal)
    np.testing.assert_allclose(restart(y), zeroed(y), rtol=1e-14)
    # The retrained policy never reads a dropped measurement.
    dropped = np.setdiff1d(np.arange(30), kept)
    np.testing.assert_array_equal(res.policy(y), res.policy(y.at[dropped].add(5.0)))
    assert not _leaves_equal(res.policy, restart)  # and it was retrained


def test_injected_nan_is_skipped_and_counted(column, states):
    """A NaN state (failed solves) leaves parameters and optimiser state unchanged."""
    config = tr.preset("all", horizon=0.5)
    data, state = _step_args(column, config, states)
    poisoned = data.initial_states.at[:, 3].set(jnp.nan)
    data = eqx.tree_at(lambda d: d.initial_states, data, poisoned)
    new, loss, info = _step(state, column, data, jax.random.PRNGKey(0))
    # The solve of a NaN state fails (diffrax may still hand back a finite J): skipped anyway.
    assert bool(info["skipped"]) and not np.any(np.asarray(info["ok"]))
    nu = lambda s: optax.tree_utils.tree_get(s.opt_state, "nu")  # RMSProp's statistics
    assert _leaves_equal(new.policy, state.policy) and _leaves_equal(nu(new), nu(state))
    assert int(new.n_skipped) == 1 and int(new.n_failed_trajectories) == 2
    # The iteration count advances (the step size is the iteration's), the next step updates.
    assert int(new.opt_state.count) == 1
    clean = tr.make_training_data(column, config, states)
    after, _, info = _step(new, column, clean, jax.random.PRNGKey(1))
    assert not bool(info["skipped"]) and not _leaves_equal(after.policy, state.policy)
    assert int(after.n_skipped) == 1


def test_a_run_whose_parameters_overflow_raises_instead_of_returning_them(column, states):
    """A finite step size so large that RMSProp's first update overflows to inf."""
    config = tr.preset("all", horizon=0.5, schedule=((2, 2),), learning_rate=1e308)
    with pytest.raises(SolverFailure, match="training ended with non-finite parameters"):
        tr.train(column, config, states, seed=0, progress=False)


class _NaNGradPolicy(AbstractPolicy):
    """The MLP plus a term whose value is finite but whose gradient is NaN on a sentinel."""

    selection: object
    mlp: MLPPolicy
    a: jax.Array

    def __call__(self, y):
        s = y[-1]  # M25 (+ noise); the sentinel noise puts it above 1
        extra = jnp.where(s > 1.0, 0.0, 1e-3 * jnp.sqrt(self.a - s))
        return self.mlp(y) + extra


@pytest.mark.slow
def test_injected_nan_gradient_skipped_training_continues(column, states):
    mlp = MLPPolicy(column, jax.random.PRNGKey(2))
    pol = _NaNGradPolicy(select_measurements(column), mlp, jnp.array(1.0))
    noise_set = np.zeros((2, 30))
    noise_set[1, -1] = 5.0  # sentinel: finite loss, NaN gradient
    config = tr.preset("all", horizon=0.5, schedule=((8, 2),), learning_rate=1e-2)
    res = tr.train(column, config, states, seed=4, noise_set=noise_set, policy=pol, progress=False)
    data = tr.make_training_data(column, config, states, noise_set)
    key = _phase_key(4, 0)
    expected = np.array(
        [
            bool(jnp.any(tr.sample_batch(jax.random.fold_in(key, i), data, 2)[1][:, -1] > 1))
            for i in range(8)
        ]
    )
    assert 0 < expected.sum() < 8  # the run hits the sentinel, but not always
    np.testing.assert_array_equal(res.history["skipped"], expected)
    assert res.n_skipped == expected.sum()
    assert np.all(np.isfinite(res.history["loss"]))  # finite losses, NaN gradients
    leaves = jax.tree_util.tree_leaves(eqx.filter(res.policy, eqx.is_inexact_array))
    assert all(np.all(np.isfinite(x)) for x in leaves)
    assert not _leaves_equal(res.policy, pol)  # the good steps did update


def _interrupted_run(column, states, config, ckpt, interrupt_at, seed):
    """Train with checkpoints every 2 iterations and interrupt at ``(phase, iteration)``."""

    def stop(phase, i, loss):
        if (phase, i) == interrupt_at:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        tr.train(
            column,
            config,
            states,
            seed=seed,
            progress=False,
            checkpoint_path=ckpt,
            checkpoint_every=2,
            callback=stop,
        )


def _resume_case(column, states, tmp_path, config, interrupt_at):
    full = tr.train(column, config, states, seed=7, progress=False)
    ckpt = tmp_path / "run.ckpt"
    _interrupted_run(column, states, config, ckpt, interrupt_at, seed=7)
    assert ckpt.exists() and not glob.glob(os.path.join(tmp_path, ".tmp-*"))
    resumed = tr.train(
        column,
        config,
        states,
        seed=7,
        progress=False,
        checkpoint_path=ckpt,
        resume=True,
        checkpoint_every=2,
    )
    assert _leaves_equal(resumed.policy, full.policy)
    for k in ("loss", "skipped", "phase"):
        np.testing.assert_array_equal(resumed.history[k], full.history[k])
    return full, resumed


def _resume_from(column, states, config, ckpt):
    """``tr.train`` resuming seed 7's run of ``config`` from ``ckpt``."""
    return tr.train(
        column, config, states, seed=7, checkpoint_path=ckpt, resume=True, progress=False
    )


def test_kill_and_resume_is_bit_identical(column, states, tmp_path):
    config = tr.preset("all", horizon=0.5, schedule=((3, 1), (3, 2)), learning_rate=1e-2)
    _resume_case(column, states, tmp_path, config, interrupt_at=(0, 4))
    # A checkpoint of another configuration or seed is refused.
    other = tr.preset("all", horizon=0.5, schedule=((3, 1), (3, 2)), learning_rate=2e-2)
    with pytest.raises(
        UserInputError,
        match=r"different configuration or seed \(learning_rate: 0.01 there, 0.02 now",
    ):
        _resume_from(column, states, other, tmp_path / "run.ckpt")
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        _resume_from(column, states, config, tmp_path / "none.ckpt")
    (tmp_path / "bad.ckpt").write_bytes(b"garbage")
    with pytest.raises(UserInputError, match="not a distil_jax training checkpoint"):
        _resume_from(column, states, config, tmp_path / "bad.ckpt")


@pytest.mark.parametrize("retrain_schedule", [None, ((6, 1),)])
def test_kill_and_resume_in_the_reg_retrain_phase(column, states, tmp_path, retrain_schedule):
    config = tr.preset(
        "reg",
        horizon=0.5,
        schedule=((4, 2),),
        retrain_schedule=retrain_schedule,
        learning_rate=1e-2,
    )
    full, resumed = _resume_case(column, states, tmp_path, config, interrupt_at=(1, 2))
    assert resumed.selected_names == full.selected_names
    assert _leaves_equal(resumed.penalised_policy, full.penalised_policy)
    n_retrain = 4 if retrain_schedule is None else 6
    np.testing.assert_array_equal(full.history["phase"], [0] * 4 + [1] * n_retrain)


def test_reg_retrain_runs_its_own_schedule(column, states, tmp_path):
    config = tr.preset(
        "reg",
        horizon=0.5,
        schedule=((3, 2),),
        retrain_schedule=((4, 1), (2, 2)),
        learning_rate=1e-2,
        final_learning_rate=1e-4,
    )
    assert config.phase_schedule(0) == ((3, 2),)
    assert config.phase_schedule(1) == ((4, 1), (2, 2))
    assert config.batch_sizes == [2, 1, 2]
    assert tr.TrainingConfig.from_json(config.to_json()) == config
    # The step size decays over each phase's own last stage.
    assert tr.learning_rate_at(config, 0, 0) == 1e-2
    np.testing.assert_allclose(tr.learning_rate_at(config, 2, 0), 1e-4)
    assert tr.learning_rate_at(config, 3, 1) == 1e-2
    np.testing.assert_allclose(tr.learning_rate_at(config, 5, 1), 1e-4)
    res = tr.train(column, config, states, seed=3, progress=False)
    np.testing.assert_array_equal(res.history["phase"], [0] * 3 + [1] * 6)
    assert res.config.retrain_schedule == ((4, 1), (2, 2))
    # --batch rescales both phases; --iterations gives each one stage of N.
    assert config.with_overrides(batch=3).batch_sizes == [3, 3, 3]
    one = config.with_overrides(iterations=5)
    assert one.phase_schedule(0) == ((5, 2),) and one.phase_schedule(1) == ((5, 2),)
    # The retrain's stages are checked like the first run's, before any work.
    with pytest.raises(ValueError, match="each retrain schedule stage must be"):
        tr.preset("reg", retrain_schedule=((10, 0),))
    with pytest.raises(ValueError, match="the retrain schedule is empty"):
        tr.preset("reg", retrain_schedule=())
    too_big = tr.preset("reg", schedule=((1, 2),), retrain_schedule=((1, 9),), replace=False)
    with pytest.raises(ValueError, match="batch size 9 exceeds the 8 initial states"):
        tr.train(column, too_big, states, progress=False)


def test_a_checkpoint_written_before_retrain_schedule_existed_resumes(column, states, tmp_path):
    config = tr.preset("all", horizon=0.5, schedule=((4, 2),), learning_rate=1e-2)
    ckpt = tmp_path / "old.ckpt"
    _interrupted_run(column, states, config, ckpt, (0, 2), seed=1)
    # Rewrite its header as version 0.1.0 wrote it: no retrain_schedule field.
    header, payload = checkpoint.read(str(ckpt))
    del header["config"]["retrain_schedule"]
    header["format"] = 2  # and without the checksum (read removes it)
    head = json.dumps(header).encode()
    ckpt.write_bytes(tr.CHECKPOINT_MAGIC + len(head).to_bytes(8, "little") + head + payload)
    resumed = tr.train(
        column, config, states, seed=1, progress=False, checkpoint_path=ckpt, resume=True
    )
    full = tr.train(column, config, states, seed=1, progress=False)
    assert _leaves_equal(resumed.policy, full.policy)


def test_a_checkpoint_of_the_previous_format_resumes(column, states, tmp_path):
    """Format 1: the tolerances as top-level rtol/atol, RMSProp's state beside the counters and
    no step guard in it; converted on reading, the run resumes exactly."""
    config = tr.preset(
        "all", horizon=0.5, schedule=((4, 2),), learning_rate=1e-2, final_learning_rate=1e-3
    )
    ckpt = tmp_path / "old.ckpt"
    _interrupted_run(column, states, config, ckpt, (0, 2), seed=1)
    header, payload = checkpoint.read(str(ckpt))
    template = (
        tr.TrainState.initial(tr.initial_policy(column, config, 1), tr.make_optimizer(config)),
        None,
    )
    state, _ = eqx.tree_deserialise_leaves(io.BytesIO(payload), template)
    params = eqx.filter(state.policy, eqx.is_inexact_array)
    rmsprop_state = state.opt_state.inner_state.inner_state  # inside apply_if_finite's
    old_opt = checkpoint._FORMAT_1_OPTIM.init(params)
    old_opt = old_opt._replace(count=jnp.asarray(2, jnp.int32), inner_state=rmsprop_state)
    old_state = (params, old_opt, jnp.zeros((), jnp.int64), state.n_failed_trajectories)
    solver = header["config"].pop("solver")
    header["config"].update(rtol=solver["rtol"], atol=solver["atol"])
    header["format"] = 1
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, (old_state, None))
    head = json.dumps(header).encode()
    ckpt.write_bytes(
        checkpoint.CHECKPOINT_MAGIC + len(head).to_bytes(8, "little") + head + buf.getvalue()
    )
    assert tr.checkpoint_progress(ckpt) == (2, 4)
    resumed = tr.train(
        column, config, states, seed=1, progress=False, checkpoint_path=ckpt, resume=True
    )
    full = tr.train(column, config, states, seed=1, progress=False)
    assert _leaves_equal(resumed.policy, full.policy)
    np.testing.assert_array_equal(resumed.history["loss"], full.history["loss"])


def test_bad_inputs_raise(column, states):
    with pytest.raises(UserInputError, match="unknown preset 'best'"):
        tr.preset("best")
    with pytest.raises(ValueError, match="width must be a positive integer"):
        tr.TrainingConfig(width=0)
    with pytest.raises(ValueError, match="horizon must be > 0"):
        tr.TrainingConfig(horizon=0.0)
    with pytest.raises(ValueError, match="horizon must be > 0"):
        tr.TrainingConfig(horizon=-5.0)
    with pytest.raises(ValueError, match="unknown measurement name"):
        tr.train(column, tr.TrainingConfig(names=("T5", "X9")), states, progress=False)
    with pytest.raises(ValueError, match=r"initial_states is empty"):
        tr.train(column, tr.preset("all"), np.zeros((0, 50)), progress=False)
    with pytest.raises(ValueError, match=r"initial_states must have shape \(N, 50\)"):
        tr.train(column, tr.preset("all"), np.zeros((4, 49)), progress=False)
    with pytest.raises(ValueError, match=r"initial_states must have shape \(N, 50\)"):
        tr.train(column, tr.preset("all"), np.zeros(50), progress=False)
    with pytest.raises(ValueError, match=r"initial_states must be finite; state 0 is not"):
        tr.train(column, tr.preset("all"), np.full((2, 50), np.nan), progress=False)
    unphysical = np.asarray(states).copy()
    unphysical[:, 25:] = -0.5
    with pytest.raises(ValueError, match=r"initial_states: holdups M_1..M_n must be > 0"):
        tr.train(column, tr.preset("all"), unphysical, progress=False)
    with pytest.raises(ValueError, match="names must be a sequence of measurement names"):
        tr.preset("all", names="T5")
    cfg = tr.preset("all", schedule=((2, 9),), replace=False)
    with pytest.raises(ValueError, match="batch size 9 exceeds the 8 initial states"):
        tr.train(column, cfg, states, progress=False)
    with pytest.raises(ValueError, match="batch size 9 exceeds"):
        data = tr.make_training_data(column, cfg, states)
        tr.sample_batch(jax.random.PRNGKey(0), data, 9)
    with pytest.raises(ValueError, match=r"noise_set must have shape \(N, 30\)"):
        tr.train(column, tr.preset("all"), states, noise_set=np.zeros((3, 4)), progress=False)
    with pytest.raises(ValueError, match="schedule stage"):
        tr.TrainingConfig(schedule=((10, 0),))
    for bad in (math.inf, math.nan, 0.0):
        with pytest.raises(ValueError, match="the learning rate must be finite and > 0"):
            tr.TrainingConfig(learning_rate=bad)
        with pytest.raises(ValueError, match="the final learning rate must be finite and > 0"):
            tr.TrainingConfig(final_learning_rate=bad)
    for bad in (math.inf, math.nan, -1.0):
        with pytest.raises(ValueError, match="need a finite λ1 >= 0"):
            tr.TrainingConfig(l1=bad)
    for bad in (2**32, -1, 1.5, True):
        with pytest.raises(UserInputError, match=r"seed must be an integer in \[0, 2\*\*32\)"):
            tr.train(column, tr.preset("all"), states, seed=bad, progress=False)
    with pytest.raises(ValueError, match="resume=True needs a checkpoint_path"):
        tr.train(column, tr.preset("all"), states, resume=True, progress=False)


def test_learning_rate_decay_over_the_last_stage():
    from distil_jax.training import TrainingConfig, learning_rate_at

    cfg = TrainingConfig(schedule=((10, 1), (5, 2)), learning_rate=1e-3, final_learning_rate=1e-5)
    lrs = [learning_rate_at(cfg, i) for i in range(15)]
    assert lrs[:10] == [1e-3] * 10
    np.testing.assert_allclose(lrs[10], 1e-3)
    np.testing.assert_allclose(lrs[14], 1e-5)
    assert all(a > b for a, b in zip(lrs[10:], lrs[11:], strict=False))
    const = TrainingConfig(schedule=((10, 1),))
    assert {learning_rate_at(const, i) for i in range(10)} == {1e-3}
    with pytest.raises(ValueError, match="final learning rate must be finite and > 0"):
        TrainingConfig(final_learning_rate=0.0)


def test_the_retrain_has_its_own_step_size_and_old_configs_read_the_same():
    from distil_jax.training import TrainingConfig, learning_rate_at

    base = TrainingConfig(l1=1e-3, schedule=((4, 1),), retrain_schedule=((6, 1), (4, 2)))
    assert (
        base.to_json().keys().isdisjoint({"retrain_learning_rate", "retrain_final_learning_rate"})
    )
    assert TrainingConfig.from_json(base.to_json()) == base
    assert {learning_rate_at(base, i, phase=1) for i in range(10)} == {1e-3}  # the first phase's
    cfg = TrainingConfig(
        l1=1e-3,
        schedule=((4, 1),),
        retrain_schedule=((6, 1), (4, 2)),
        retrain_learning_rate=1e-2,
        retrain_final_learning_rate=1e-4,
    )
    assert {learning_rate_at(cfg, i) for i in range(4)} == {1e-3}  # the penalised phase unchanged
    lrs = [learning_rate_at(cfg, i, phase=1) for i in range(10)]
    assert lrs[:6] == [1e-2] * 6
    np.testing.assert_allclose(lrs[9], 1e-4)
    assert TrainingConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ValueError, match="retrain learning rate must be finite and > 0"):
        TrainingConfig(retrain_learning_rate=-1.0)


def test_a_given_policy_is_what_the_result_config_describes(column, states):
    # preset "sel" says T5/T10/T16/T21 at width 150; the policy given reads T1 at width 4.
    pol = MLPPolicy(column, jax.random.PRNGKey(3), names=["T1"], width=4)
    cfg = tr.preset("sel", horizon=0.2, schedule=((1, 1),))
    res = tr.train(column, cfg, states, seed=0, progress=False, policy=pol)
    assert res.config.names == ("T1",) and res.config.width == 4
    assert res.policy.measurement_names == ("T1",)
    assert tr.TrainingConfig.from_json(res.config.to_json()) == res.config


def test_progress_goes_to_the_meter_given(column, states):
    from distil_jax.progress import AbstractProgressMeter, Progress

    class Recorder(AbstractProgressMeter):
        def start(self, total, desc, unit="it", initial=0):
            self.started = (total, desc, initial)
            self.updates, self.closed = [], False
            meter = self

            class _P(Progress):
                def update(self, n=1, **postfix):
                    meter.updates.append((n, postfix))

                def close(self):
                    meter.closed = True

            return _P()

    rec = Recorder()
    cfg = tr.preset("all", horizon=0.2, schedule=((2, 1),))
    tr.train(column, cfg, states, seed=0, progress=rec)
    assert rec.started == (2, "train all", 0) and rec.closed
    assert [n for n, _ in rec.updates] == [1, 1] and set(rec.updates[0][1]) == {"loss", "skipped"}
    with pytest.raises(TypeError, match="progress must be True, False or an AbstractProgress"):
        tr.train(column, cfg, states, seed=0, progress="yes")


def test_the_log_mean_objective_is_mean_log_j_and_is_recorded(column, states):
    from distil_jax.training import TrainingConfig
    from distil_jax.training.data import sample_batch

    cfg = TrainingConfig(schedule=((4, 2),), objective="log_mean")
    saved = json.loads(json.dumps(cfg.to_json()))
    assert saved["objective"] == "log_mean" and TrainingConfig.from_json(saved) == cfg
    assert "objective" not in TrainingConfig().to_json()  # older files read as "mean"
    assert tr.LossSpec.of(cfg).objective == "log_mean"
    with pytest.raises(ValueError, match="objective must be one of"):
        TrainingConfig(objective="median")

    from distil_jax.closed_loop import SolverOptions

    # vmap: each member solved on its own, so a member's J is the same alone and in the batch
    mean, log = (
        tr.LossSpec(0.5, solver=SolverOptions(batching="vmap"), objective=o)
        for o in ("mean", "log_mean")
    )
    data, state = _step_args(column, cfg, states)
    batch = sample_batch(jax.random.PRNGKey(3), data, 2)
    mean_value, (J, _) = tr.loss(state.policy, column, batch, mean)
    log_value, (J_log, _) = tr.loss(state.policy, column, batch, log)
    np.testing.assert_array_equal(J, J_log)  # the same closed loops, reduced another way
    assert float(mean_value) == pytest.approx(float(np.mean(J)), rel=1e-12)
    assert float(log_value) == pytest.approx(float(np.mean(np.log(J))), rel=1e-12)
    # Its gradient weights each member by 1 / J_i: ∇ mean log J = mean(∇J_i / J_i).
    params, static = eqx.partition(state.policy, eqx.is_inexact_array)

    def member(p, i):
        one = tuple(a[i : i + 1] for a in batch)
        return tr.loss(eqx.combine(p, static), column, one, mean)[0]

    grads = [eqx.filter_grad(member)(params, i) for i in range(2)]
    expected = jax.tree_util.tree_map(lambda a, b: (a / J[0] + b / J[1]) / 2, *grads)
    got = eqx.filter_grad(lambda p: tr.loss(eqx.combine(p, static), column, batch, log)[0])(params)
    for a, b in zip(
        jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(expected), strict=True
    ):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-14)


def test_changing_disturbances_follow_the_papers_sequences(column, states):
    """``disturbances="changes"``: each member starts where the constant draw puts it, then one
    disturbance at a time moves to another of its levels after a dwell of 0.5–10 min."""
    changing = tr.TrainingConfig(disturbances="changes", horizon=20.0)
    constant = tr.TrainingConfig(disturbances="levels", horizon=20.0)
    key = jax.random.PRNGKey(5)
    _, _, seq = tr.sample_batch(key, tr.make_training_data(column, changing, states), 64)
    _, _, d0 = tr.sample_batch(key, tr.make_training_data(column, constant, states), 64)
    times, values = np.asarray(seq.times), np.asarray(seq.values)
    assert times.shape == (64, 42) and values.shape == (64, 42, 3)  # 40 changes fit in 20 min
    np.testing.assert_array_equal(values[:, 0], np.asarray(d0))
    assert np.all(times[:, 0] == 0.0) and np.all(np.diff(times, axis=1) > 0)
    dwell = np.diff(times[:, :-1], axis=1)
    np.testing.assert_allclose(np.unique(np.round(dwell, 9)), np.linspace(0.5, 10.0, 10))
    steps = np.diff(values[:, :-1], axis=1) != 0  # (64, 40, 3): which component changed
    assert np.all(steps.sum(axis=2) == 1)
    levels = np.asarray(tr.disturbance_levels(column))
    assert all(np.all(np.isin(values[..., j], levels[:, j])) for j in range(3))
    assert len(np.unique(np.argmax(steps, axis=2))) == 3  # every disturbance gets changed


def test_changing_disturbances_train_in_one_joint_solve(column, states):
    """The joint solve over stacked per-member sequences gives each member's own J (as its
    single solve with that sequence) within the default step budget (the solves step to the
    jumps), differs from the constant-d loss, and a step trains."""
    from distil_jax.closed_loop import SolverOptions, batch_objective, trajectory_objective

    config = tr.TrainingConfig(preset="sel", disturbances="changes", horizon=20.0)
    data = tr.make_training_data(column, config, states)
    z0s, noises, seq = tr.sample_batch(jax.random.PRNGKey(2), data, 4)
    policy = tr.initial_policy(column, config, 0)
    J, ok = batch_objective(column, policy, z0s, noises, seq, 20.0)
    assert bool(jnp.all(ok))
    for b in range(4):
        member = jax.tree_util.tree_map(lambda a, b=b: a[b], seq)
        Jb, _ = trajectory_objective(column, policy, z0s[b], noises[b], member, 20.0)
        np.testing.assert_allclose(float(J[b]), float(Jb), rtol=1e-4)
    Jv, _ = batch_objective(
        column, policy, z0s, noises, seq, 20.0, options=SolverOptions(batching="vmap")
    )
    np.testing.assert_allclose(np.asarray(J), np.asarray(Jv), rtol=1e-4)
    J0, _ = batch_objective(column, policy, z0s, noises, seq.values[:, 0], 20.0)
    # Every member's first change falls inside the horizon (the longest dwell is 10 min).
    assert np.all(np.abs(np.asarray(J - J0)) > 1e-3 * np.asarray(J0))
    state = tr.TrainState.initial(policy, tr.make_optimizer(config))
    spec = tr.LossSpec.of(config)
    state, loss, info = tr.make_step(state, column, data, jax.random.PRNGKey(2), 4, spec)
    assert np.isfinite(float(loss)) and not bool(info["skipped"])
    with pytest.raises(ValueError, match=r"\(4, K, 3\) \(stacked sequences\)"):
        bad = jax.tree_util.tree_map(lambda a: a[:2], seq)
        batch_objective(column, policy, z0s, noises, bad, 20.0)
    with pytest.raises(ValueError, match="'levels', 'nominal' or 'changes'"):
        tr.TrainingConfig(disturbances="steps")
    with pytest.raises(ValueError, match="a fixed step does not stop at a disturbance change"):
        tr.TrainingConfig(disturbances="changes", solver=SolverOptions(step="fixed", dt=0.05))
    with pytest.raises(ValueError, match="at least 2 levels"):
        tr.TrainingData(states, None, data.noise_model, column.d_nominal[None], dwell_levels=(1.0,))


def test_the_gradient_is_clipped_to_clip_norm_before_rmsprop(column, states):
    cfg = tr.TrainingConfig(schedule=((4, 2),), clip_norm=1e-3)
    saved = json.loads(json.dumps(cfg.to_json()))
    assert saved["clip_norm"] == 1e-3 and tr.TrainingConfig.from_json(saved) == cfg
    assert "clip_norm" not in tr.TrainingConfig().to_json()  # older files read as unclipped
    for bad in (0.0, -1.0, math.inf, math.nan, True, "1e-3"):
        with pytest.raises(ValueError, match="clip_norm must be a finite number > 0, or None"):
            tr.TrainingConfig(clip_norm=bad)
    clipped, plain = (
        tr.make_optimizer(cfg),
        tr.make_optimizer(tr.TrainingConfig(schedule=((4, 2),))),
    )
    assert clipped is tr.make_optimizer(cfg) and clipped is not plain
    g = {"w": jnp.array([3e-3, 4e-3])}  # global norm 5e-3: clipped to 1e-3, a factor 1/5
    _, s_clip = clipped.update(g, clipped.init(g))
    _, s_plain = plain.update(g, plain.init(g))
    nu = lambda s: optax.tree_utils.tree_get(s, "nu")["w"]
    np.testing.assert_allclose(nu(s_clip) * 25.0, nu(s_plain), rtol=1e-12)
    np.testing.assert_allclose(nu(s_plain), 0.1 * g["w"] ** 2, rtol=1e-12)  # RMSProp's decay 0.9
    small = {"w": jnp.array([3e-4, 4e-4])}  # below the clip: untouched
    _, s_small = clipped.update(small, clipped.init(small))
    np.testing.assert_allclose(nu(s_small), 0.1 * small["w"] ** 2, rtol=1e-12)
    # The finiteness guard still sees the raw gradient, and training states read its count.
    data, state = _step_args(column, cfg, states)
    assert int(state.n_skipped) == 0
    bad_g = {"w": jnp.array([jnp.nan, 1.0])}
    _, s_bad = clipped.update(bad_g, clipped.init(bad_g))
    assert int(optax.tree_utils.tree_get(s_bad, "total_notfinite")) == 1


def test_a_clipped_run_resumes_bit_identically_and_refuses_an_unclipped_checkpoint(
    column, states, tmp_path
):
    # Over half a minute the gradients are far below a κ_sel's 4e-4: a clip that binds.
    clipped = tr.preset(
        "all", horizon=0.5, schedule=((3, 1), (3, 2)), learning_rate=1e-2, clip_norm=1e-9
    )
    full, _ = _resume_case(column, states, tmp_path, clipped, interrupt_at=(0, 4))
    assert full.config.clip_norm == 1e-9
    plain = dataclasses.replace(clipped, clip_norm=None)
    unclipped = tr.train(column, plain, states, seed=7, progress=False)
    assert not _leaves_equal(unclipped.policy, full.policy)  # the clip changed the run
    with pytest.raises(UserInputError, match="different configuration or seed"):
        _resume_from(column, states, plain, tmp_path / "run.ckpt")
