"""The polish: L-BFGS on one fixed sample after the stochastic phases (TrainingConfig)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from distil_jax import training as tr
from distil_jax.training import loop
from distil_jax.training.loop import _phase_key


@pytest.fixture(scope="module")
def states(column):
    return tr.open_loop_states(column, jax.random.PRNGKey(11), 8)


def _params(policy):
    return jax.tree_util.tree_leaves(eqx.filter(policy, eqx.is_inexact_array))


def _plain(**kw):
    return tr.preset("all", horizon=0.5, schedule=((3, 2),), learning_rate=1e-2, **kw)


# Every polish here: a sample of 4 over 0.75 minutes (one compilation of the polish's step).
POLISH = {"polish_batch": 4, "polish_horizon": 0.75}


def test_the_polish_is_lbfgs_on_one_fixed_sample_after_the_phases(column, states):
    config = _plain(polish_iterations=4, **POLISH)
    res = tr.train(column, config, states, seed=7, progress=False)
    np.testing.assert_array_equal(res.history["phase"], [0, 0, 0, 1, 1, 1, 1])
    polish = res.history["loss"][3:]
    assert np.all(np.diff(polish) <= 0) and polish[-1] < 0.9 * polish[0]
    assert config.phase_lengths == [3, 4]  # the polish counts as the last phase
    summary = res.summary()  # the minibatch losses apart from the fixed sample's objective
    assert summary["iterations"] == 7 and summary["polish_objective_end"] == polish[-1]
    assert summary["final_loss_mean_last_50"] == pytest.approx(np.mean(res.history["loss"][:3]))
    # The same by hand: the unpolished run's policy, the sample of the polish's key stream,
    # optax's L-BFGS on the sample's mean J.
    start = tr.train(column, _plain(), states, seed=7, progress=False).policy
    data = tr.make_training_data(column, config, states)
    batch = tr.sample_batch(_phase_key(7, 1), data, 4)
    params, static = eqx.partition(start, eqx.is_inexact_array)
    spec = tr.LossSpec(0.75)  # the polish's horizon, not the run's

    def value_fn(p):
        return tr.loss(eqx.combine(p, static), column, batch, spec)[0]

    opt = optax.lbfgs()

    @jax.jit
    def iteration(params, state):
        value, grad = optax.value_and_grad_from_state(value_fn)(params, state=state)
        updates, state = opt.update(grad, state, params, value=value, grad=grad, value_fn=value_fn)
        return optax.apply_updates(params, updates), state, value

    state = opt.init(params)
    values = []
    for _ in range(4):
        params, state, value = iteration(params, state)
        values.append(float(value))
    np.testing.assert_allclose(polish, values, rtol=1e-9)
    for a, b in zip(_params(res.policy), jax.tree_util.tree_leaves(params), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-12)
    assert value_fn(params) < values[0]


def test_polish_settings_are_checked_and_saved_only_when_used():
    assert "polish_iterations" not in _plain().to_json()  # earlier configs read the same
    assert "polish_horizon" not in _plain(polish_iterations=5).to_json()
    cfg = _plain(polish_iterations=5, polish_batch=16, polish_horizon=40)
    saved = cfg.to_json()
    assert (saved["polish_iterations"], saved["polish_batch"], saved["polish_horizon"]) == (
        5,
        16,
        40,
    )
    assert tr.TrainingConfig.from_json(saved) == cfg and cfg.polish_phase == 1
    assert tr.preset("reg", polish_iterations=2).polish_phase == 2  # after κ_reg's retrain
    with pytest.raises(ValueError, match="polish_iterations must be an integer >= 0; got -1"):
        _plain(polish_iterations=-1)
    with pytest.raises(ValueError, match="polish_batch must be an integer >= 1; got 0"):
        _plain(polish_iterations=2, polish_batch=0)
    with pytest.raises(ValueError, match="polish_iterations must be an integer >= 0; got True"):
        _plain(polish_iterations=True)
    with pytest.raises(ValueError, match="polish_horizon must be a finite number > 0"):
        _plain(polish_iterations=2, polish_horizon=float("inf"))
    with pytest.raises(ValueError, match="needs an unpenalised last phase"):
        tr.preset("reg", retrain=False, polish_iterations=2)


def _same_params(a, b) -> None:
    for x, y in zip(_params(a), _params(b), strict=True):
        np.testing.assert_array_equal(x, y)


def test_a_reg_run_interrupted_in_its_polish_resumes_bit_identically(column, states, tmp_path):
    config = tr.preset(
        "reg", horizon=0.5, schedule=((2, 2),), learning_rate=1e-2, polish_iterations=3, **POLISH
    )
    ckpt = tmp_path / "run.ckpt"

    def run(**kw):
        return tr.train(column, config, states, seed=7, progress=False, **kw)

    full = run()
    np.testing.assert_array_equal(full.history["phase"], [0, 0, 1, 1, 2, 2, 2])

    def stop(phase, i, loss):
        if (phase, i) == (2, 1):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run(checkpoint_path=ckpt, checkpoint_every=2, callback=stop)
    assert tr.checkpoint_progress(ckpt) == (6, 7)  # inside the polish: its L-BFGS state
    resumed = run(checkpoint_path=ckpt, resume=True, checkpoint_every=1)
    _same_params(resumed.policy, full.policy)
    np.testing.assert_array_equal(resumed.history["loss"], full.history["loss"])
    assert resumed.selected_names == full.selected_names
    _same_params(resumed.penalised_policy, full.penalised_policy)
    # The finished run's checkpoint resumes to the same policy.
    assert tr.checkpoint_progress(ckpt) == (7, 7)
    _same_params(run(checkpoint_path=ckpt, resume=True).policy, full.policy)


def test_a_polish_that_ends_non_finite_keeps_the_last_finite_policy(column, states, monkeypatch):
    real = loop.polish_step
    calls = []

    def failing(state, plant, batch, spec):
        new, value = real(state, plant, batch, spec)
        calls.append(new)
        if len(calls) == 2:  # the second iteration's update overflows
            bad = jax.tree_util.tree_map(
                lambda x: x * jnp.nan, eqx.filter(new.policy, eqx.is_inexact_array)
            )
            new = eqx.tree_at(lambda s: s.policy, new, eqx.combine(bad, new.policy))
        return new, value

    monkeypatch.setattr(loop, "polish_step", failing)
    res = tr.train(column, _plain(polish_iterations=4, **POLISH), states, seed=7, progress=False)
    assert len(calls) == 2  # no iteration after the failed one is computed
    np.testing.assert_array_equal(res.history["skipped"], [False] * 4 + [True] * 3)
    assert res.n_skipped == 3 and np.all(np.isnan(res.history["loss"][5:]))
    _same_params(res.policy, calls[0].policy)


def test_the_study_polishes_the_policies_its_preset_names():
    import dataclasses

    from distil_jax.reproduce import POLICY_NAMES, PRESETS, training_config

    preset = dataclasses.replace(PRESETS["full"], polish=(("sel", 7),), polish_horizon=33.0)
    for name in POLICY_NAMES:
        cfg = training_config(name, preset)
        if name == "sel":
            assert (cfg.polish_iterations, cfg.polish_batch, cfg.polish_horizon) == (7, 256, 33.0)
        else:
            assert cfg.polish_iterations == 0 and "polish_iterations" not in cfg.to_json()
    assert preset.to_json()["polish"] == [["sel", 7]]
    assert "polish" not in PRESETS["quick"].to_json()  # its study directories resume as before
