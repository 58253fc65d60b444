"""Policies with internal states c (StatefulMLPPolicy): the closed loop integrates c, gradients
against finite differences, training, saving and loading, the online forms, the CLI."""

import json
from typing import ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import distil_jax as dj
from distil_jax.closed_loop import (
    SolverOptions,
    batch_objective,
    sample_times,
    simulate,
    simulate_sampled,
)
from distil_jax.disturbances import DisturbanceSequence
from distil_jax.errors import UserInputError
from distil_jax.online import JitPolicy, NumpyPolicy, to_casadi
from distil_jax.policy import MLPPolicy, StatefulMLPPolicy, policy_with_params, trainable_params
from distil_jax.policy_io import _metadata_digest, load_policy, save_policy

SEL = ["T5", "T10", "T16", "T21"]
TIGHT = SolverOptions(solver=diffrax.Tsit5(), rtol=1e-10, atol=1e-12)


def _stateful(column, seed=0, width=8, n_memory=2):
    """A stateful policy whose states move and matter: the memory weights at full Glorot
    scale (memory_scale=1), so that c changes by ~0.1 per sample and feeds back into u."""
    key = jax.random.PRNGKey(seed)
    return StatefulMLPPolicy(
        column, key, names=SEL, width=width, n_memory=n_memory, memory_scale=1.0
    )


def _step_sequence():
    """F +5 % at 1 min, z_F −5 % at 3 min (a sequence with two jumps)."""
    t = jnp.array([0.0, 1.0, 3.0, 10.0])
    d = jnp.array([[1.0, 0.5, 1.0], [1.05, 0.5, 1.0], [1.05, 0.475, 1.0], [1.05, 0.475, 1.0]])
    return DisturbanceSequence(t, d)


# ------------------------------------------------------------------ the closed loop
def test_continuous_closed_loop_integrates_the_states(column):
    policy = _stateful(column)
    z0 = column.steady_state()
    ts = jnp.linspace(0.0, 5.0, 11)
    sol = simulate(column, policy, z0, _step_sequence(), ts, options=TIGHT)
    assert sol.cs.shape == (11, 2)
    np.testing.assert_array_equal(sol.cs[0], policy.initial_controller_state())
    assert np.all(np.abs(np.asarray(sol.cs[-1] - sol.cs[0])) > 0.1)  # the states move
    # The applied inputs are κ(y, c) at the saved states, and c matters: κ(y, c0) differs.
    y = jax.vmap(column.measurements)(sol.zs, sol.ds)
    np.testing.assert_allclose(sol.us, jax.vmap(policy.output)(y, sol.cs), rtol=1e-14)
    assert not np.allclose(sol.us[-1], policy(y[-1]), rtol=1e-4)
    # dc/dt = state_rhs(y, c): the saved c agree with a trapezoidal integral of the rate.
    rate = np.asarray(jax.vmap(policy.state_rhs)(y, sol.cs))
    trapezoid = np.asarray(sol.cs[0]) + np.concatenate(
        [np.zeros((1, 2)), np.cumsum(0.5 * 0.5 * (rate[1:] + rate[:-1]), axis=0)]
    )
    np.testing.assert_allclose(sol.cs, trapezoid, atol=2e-3)


def test_sampled_closed_loop_integrates_the_states_with_the_held_measurement(column):
    policy = _stateful(column)
    z0 = column.steady_state()
    res = simulate_sampled(column, policy, _step_sequence(), z0, 3.0, dt=0.5, options=TIGHT)
    assert res.c.shape == (7, 2)
    np.testing.assert_array_equal(res.c[0], policy.initial_controller_state())
    assert np.all(np.abs(res.c[-1] - res.c[0]) > 0.05)
    # Each sample applies κ(y_k, c_k) and holds it.
    y = np.asarray(jax.vmap(column.measurements)(jnp.asarray(res.z), jnp.asarray(res.d)))
    np.testing.assert_allclose(res.u, jax.vmap(policy.output)(y, res.c), rtol=1e-14)


def _static_twin(column, stateful):
    """The MLPPolicy computing what ``stateful`` does when its states do not feed back."""
    k = len(stateful.selection)
    static = MLPPolicy(column, jax.random.PRNGKey(99), names=SEL, width=stateful.width)
    return eqx.tree_at(
        lambda p: (p.H, p.W0, p.b0, p.W1, p.b1),
        static,
        (stateful.H, stateful.W0[:, :k], stateful.b0, stateful.W1, stateful.b1),
    )


def test_a_stateful_policy_whose_states_do_not_feed_back_is_the_static_policy(column):
    # The new code path (controller states in the ODE) leaves a static policy's objective as it
    # was: the twin static policy gives the same objective, to the tight tolerances (the extra
    # states change the error norm, so the steps are not identical).
    stateful = _stateful(column)
    k = len(stateful.selection)
    stateful = eqx.tree_at(lambda p: p.W0, stateful, stateful.W0.at[:, k:].set(0.0))
    static = _static_twin(column, stateful)
    z0 = column.steady_state()
    ts = jnp.linspace(0.0, 5.0, 6)
    a = simulate(column, stateful, z0, _step_sequence(), ts, options=TIGHT)
    b = simulate(column, static, z0, _step_sequence(), ts, options=TIGHT)
    assert b.cs.shape == (6, 0)
    np.testing.assert_allclose(a.us, b.us, rtol=1e-9)
    np.testing.assert_allclose(a.total_objective, b.total_objective, rtol=1e-8)
    assert float(b.total_objective) > 0


# ------------------------------------------------------------------ gradients, training
def _batch(column):
    z0s = jnp.stack([column.steady_state(), column.equimolar_state()])
    ds = jnp.stack([column.d_nominal, column.d_nominal * jnp.array([1.05, 0.95, 0.9])])
    return z0s, jnp.zeros((2, column.n_measurements)), ds


def test_gradient_against_central_finite_differences(column):
    policy = _stateful(column)
    z0s, noises, ds = _batch(column)
    params = trainable_params(policy)

    def J(p):
        pol = policy_with_params(policy, p)
        return jnp.sum(batch_objective(column, pol, z0s, noises, ds, 2.0, options=TIGHT)[0])

    g = eqx.filter_jit(jax.grad(J))(params)
    J_jit = eqx.filter_jit(J)
    leaves, tree = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(jax.random.PRNGKey(5), len(leaves))
    v_all = jax.tree_util.tree_unflatten(
        tree, [jax.random.normal(k, x.shape) for k, x in zip(keys, leaves, strict=True)]
    )
    # Every direction, and one along the memory weights alone (Wc, bc act only through c).
    zeros = jax.tree_util.tree_map(jnp.zeros_like, v_all)
    memory = eqx.tree_at(lambda p: (p.Wc, p.bc), zeros, (v_all.Wc, v_all.bc))
    for v in (v_all, memory):
        along = lambda s, v=v: jax.tree_util.tree_map(lambda x, d: x + s * d, params, v)
        eps = 1e-5
        fd = (float(J_jit(along(eps))) - float(J_jit(along(-eps)))) / (2 * eps)
        pairs = zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(v), strict=True)
        ad = sum(float(jnp.vdot(a, b)) for a, b in pairs)
        assert abs(ad) > 1e-8
        np.testing.assert_allclose(ad, fd, rtol=1e-6)


def test_training_a_stateful_policy_decreases_its_loss(column):
    states = dj.training.open_loop_states(column, jax.random.PRNGKey(11), 4)
    config = dj.TrainingConfig(
        schedule=((12, 4),),
        horizon=2.0,
        noise=False,
        disturbances="nominal",
        replace=False,
        learning_rate=3e-3,
    )
    init = _stateful(column, width=6)
    result = dj.train(column, config, states, policy=init, progress=False)
    assert isinstance(result.policy, StatefulMLPPolicy)
    assert result.config.names == tuple(SEL) and result.n_skipped == 0
    loss = np.asarray(result.history["loss"])
    assert loss.shape == (12,) and np.all(np.isfinite(loss))
    # One fixed minibatch (all four states, nominal d, no noise): the loss is deterministic.
    assert loss[-1] < 0.9 * loss[0]
    assert np.all(np.diff(loss) < 0)
    # The memory weights were trained too.
    assert not np.array_equal(result.policy.Wc, init.Wc)


# ------------------------------------------------------------------ saving and loading
def _leaves_equal(a, b) -> bool:
    la = jax.tree_util.tree_leaves(eqx.filter(a, eqx.is_array))
    lb = jax.tree_util.tree_leaves(eqx.filter(b, eqx.is_array))
    return len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb, strict=True))


def test_save_and_load_a_stateful_policy(tmp_path, column):
    policy = _stateful(column, seed=3, n_memory=3)
    policy = eqx.tree_at(lambda p: p.bc, policy, jnp.array([0.1, -0.2, 0.3]))
    save_policy(tmp_path / "mem", policy, column=column, seed=1)
    loaded, meta = load_policy(tmp_path / "mem")
    assert type(loaded) is StatefulMLPPolicy and _leaves_equal(loaded, policy)
    assert loaded.n_memory == 3 and loaded.width == 8 and loaded.measurement_names == tuple(SEL)
    assert (loaded.u_low, loaded.u_high) == (policy.u_low, policy.u_high)
    assert meta["policy_class"] == "StatefulMLPPolicy" and meta["n_memory"] == 3
    assert meta["output_bounds"] == {"low": list(policy.u_low), "high": list(policy.u_high)}
    assert meta["column"] == {"n_stages": 25, "feed_stage": 13}
    y = column.measurements(column.equimolar_state(), column.d_nominal)
    c = jnp.array([0.5, -1.0, 2.0])
    np.testing.assert_array_equal(loaded.output(y, c), policy.output(y, c))
    np.testing.assert_array_equal(loaded.state_rhs(y, c), policy.state_rhs(y, c))
    # plant= is the same as column=; a wrong n_memory in the metadata is refused: by its
    # checksum, and by the architecture check in a file crafted to pass the checksum.
    assert _leaves_equal(load_policy(tmp_path / "mem", plant=column)[0], policy)
    meta_path = tmp_path / "mem.json"
    bad = dict(meta, n_memory=2)
    meta_path.write_text(json.dumps(bad))
    with pytest.raises(UserInputError, match="checksum differs"):
        load_policy(tmp_path / "mem")
    meta_path.write_text(json.dumps(dict(bad, metadata_sha256=_metadata_digest(bad))))
    with pytest.raises(UserInputError, match="does not match its metadata"):
        load_policy(tmp_path / "mem")
    del bad["n_memory"]
    meta_path.write_text(json.dumps(dict(bad, metadata_sha256=_metadata_digest(bad))))
    with pytest.raises(UserInputError, match="incomplete: 'n_memory'"):
        load_policy(tmp_path / "mem")


class Tanks(dj.AbstractPlant):
    """Two tanks, each filled by one input and drained in proportion to the disturbance w: a
    plant other than the column, with the default output box [u_min, u_max]."""

    u_nominal: jax.Array
    u_min: jax.Array
    u_max: jax.Array
    d_nominal: jax.Array
    d_min: jax.Array
    d_max: jax.Array
    state_names: ClassVar[tuple[str, ...]] = ("h1", "h2")
    input_names: ClassVar[tuple[str, ...]] = ("q1", "q2")
    disturbance_names: ClassVar[tuple[str, ...]] = ("w",)
    measurement_names: ClassVar[tuple[str, ...]] = ("h1", "h2", "w")

    def __init__(self):
        self.u_nominal, self.u_min, self.u_max = map(jnp.array, ([1.0, 1.0], [0, 0.25], [2, 3.0]))
        self.d_nominal, self.d_min, self.d_max = map(jnp.array, ([1.0], [0.5], [1.5]))

    def dynamics(self, z, u, d, ops):
        return u - d * z

    def outputs(self, z, d, ops):
        return ops.concat([z, d])

    def cost(self, z, u, ops):
        return (z[0] - 1.0) ** 2 + (z[1] - 1.0) ** 2


def test_a_policy_for_another_plant_saves_and_needs_its_plant_to_load(tmp_path):
    plant = Tanks()
    policy = StatefulMLPPolicy(plant, jax.random.PRNGKey(0), width=5, n_memory=1)
    assert (policy.u_low, policy.u_high) == ((0.0, 0.25), (2.0, 3.0))
    save_policy(tmp_path / "tanks", policy, plant=plant)
    meta = json.loads((tmp_path / "tanks.json").read_text())
    assert meta["column"] is None and meta["plant"] == {
        "class": "Tanks",
        "input_names": ["q1", "q2"],
    }
    assert meta["candidate_names"] == ["h1", "h2", "w"] and meta["n_candidates"] == 3
    with pytest.raises(
        UserInputError, match="saved for a Tanks plant.*load_policy\\(path, plant\\)"
    ):
        load_policy(tmp_path / "tanks")
    loaded, _ = load_policy(tmp_path / "tanks", plant)
    assert _leaves_equal(loaded, policy) and loaded.u_high == (2.0, 3.0)
    with pytest.raises(UserInputError, match="mismatched architecture"):
        load_policy(tmp_path / "tanks", dj.Column())
    with pytest.raises(ValueError, match="plant \\(Tanks\\) .*has 3"):
        save_policy(tmp_path / "col", _stateful(dj.Column()), plant=plant)
    with pytest.raises(ValueError, match="plant= or column=, not both"):
        save_policy(tmp_path / "x", policy, plant=plant, column=dj.Column())


# ------------------------------------------------------------------ the online forms
def test_online_forms_agree_with_each_other_and_with_the_sampled_closed_loop(column):
    policy = _stateful(column)
    z0 = column.steady_state()
    t_end, dt = 5.0, 0.5
    res = simulate_sampled(column, policy, _step_sequence(), z0, t_end, dt=dt, options=TIGHT)
    ys = np.asarray(jax.vmap(column.measurements)(jnp.asarray(res.z), jnp.asarray(res.d)))
    fc = to_casadi(policy, dt=dt)
    assert fc.name_in() == ["y", "c"] and fc.name_out() == ["u", "c_next"]
    forms = {"jit": JitPolicy(policy, dt=dt), "numpy": NumpyPolicy(policy, dt=dt)}
    got = {name: ([], []) for name in (*forms, "casadi")}
    c = np.asarray(policy.initial_controller_state())
    for y in ys:
        for name, form in forms.items():
            got[name][1].append(form.state)
            got[name][0].append(form(y))
        got["casadi"][1].append(c)
        u, c = (np.asarray(a).ravel() for a in fc(y, c))
        got["casadi"][0].append(u)
    us = {name: np.array(u) for name, (u, _) in got.items()}
    cs = {name: np.array(c) for name, (_, c) in got.items()}
    # The three forms: one RK4 discretisation, equal to round-off.
    for name in ("numpy", "casadi"):
        np.testing.assert_allclose(us[name], us["jit"], rtol=0, atol=1e-13)
        np.testing.assert_allclose(cs[name], cs["jit"], rtol=0, atol=1e-12)
    # Against the sampled closed loop (its adaptive solve of c at 1e-10): one RK4 step per
    # sample is good to ~1e-7 in c over the run (about the default solver's own error).
    np.testing.assert_allclose(cs["jit"], res.c, rtol=0, atol=5e-7)
    np.testing.assert_allclose(us["jit"], res.u_controller, rtol=0, atol=5e-8)
    # More RK4 steps per sample converge to it.
    fine, fine_c = JitPolicy(policy, dt=dt, substeps=8), []
    for y in ys:
        fine_c.append(fine.state)
        fine(y)
    np.testing.assert_allclose(fine_c, res.c, rtol=0, atol=1e-10)
    # reset() goes back to c0 and the calls repeat.
    f = forms["numpy"]
    f.reset()
    np.testing.assert_array_equal(f.state, policy.initial_controller_state())
    np.testing.assert_allclose(f(ys[0]), us["numpy"][0], rtol=0, atol=0)
    assert repr(forms["jit"]).startswith("JitPolicy(4 inputs, 2 states, dt 0.5: T5,")


def test_online_forms_refuse_non_finite_measurements_and_keep_their_state(column):
    policy = _stateful(column)
    y = np.asarray(column.measurements(column.steady_state(), column.d_nominal))
    for form in (JitPolicy(policy), NumpyPolicy(policy)):
        form(y)
        c = form.state
        bad = y.copy()
        bad[15] = np.nan  # T16
        with pytest.raises(ValueError, match=r"measurement T16 \(entry 15\) is nan"):
            form(bad)
        np.testing.assert_array_equal(form.state, c)  # not advanced
        bad = y.copy()
        bad[0] = np.nan  # T1: not read by the policy
        form(bad)
        assert not np.array_equal(form.state, c)


def test_online_forms_check_their_sample_time(column):
    policy = _stateful(column)
    for bad, match in ((0.0, "dt must be > 0"), (np.inf, "finite number"), ("1", "finite")):
        for make in (JitPolicy, NumpyPolicy, to_casadi):
            with pytest.raises(ValueError, match=match):
                make(policy, dt=bad)
    with pytest.raises(ValueError, match="substeps must be a positive integer"):
        NumpyPolicy(policy, substeps=0)


def test_online_forms_of_another_plants_policy(column):
    # Tanks' box [u_min, u_max] is not the paper's (½u_max, u_max): the general output transform.
    plant = Tanks()
    key = jax.random.PRNGKey(2)
    ys = np.asarray(jax.random.uniform(key, (6, 3), minval=0.0, maxval=2.0))
    for policy in (
        MLPPolicy(plant, key, width=4),
        StatefulMLPPolicy(plant, key, width=4, n_memory=1, memory_scale=1.0),
    ):
        fc = to_casadi(policy)
        jit, num = JitPolicy(policy), NumpyPolicy(policy)
        c = np.asarray(policy.initial_controller_state())
        for y in ys:
            expected = np.asarray(policy.output(jnp.asarray(y), jnp.asarray(c)))
            out = fc(y, c) if c.size else (fc(y),)
            np.testing.assert_allclose(np.asarray(out[0]).ravel(), expected, atol=1e-13)
            np.testing.assert_allclose(jit(y), expected, rtol=0, atol=1e-13)
            np.testing.assert_allclose(num(y), expected, rtol=0, atol=1e-13)
            assert np.all(
                (expected > np.asarray(plant.u_min)) & (expected < np.asarray(plant.u_max))
            )
            c = np.asarray(out[1]).ravel() if c.size else c


# ------------------------------------------------------------------ the command line
def test_simulate_command_runs_a_saved_stateful_policy(tmp_path, capsys, column):
    from distil_jax.cli import main

    policy = _stateful(column)
    save_policy(tmp_path / "mem", policy, column=column)
    seq = tmp_path / "seq.csv"
    seq.write_text("t,F,zF,qF\n0,1,0.5,1\n1,1.05,0.5,1\n2,1.05,0.5,1\n")
    out = tmp_path / "run.csv"
    argv = ["simulate", "--controller", str(tmp_path / "mem"), "--disturbances", str(seq)]
    assert main([*argv, "--out", str(out)]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    # The same run in Python: the continuous closed loop from the equimolar state.
    seq_py = dj.read_disturbances(seq)
    sol = simulate(
        column, policy, column.equimolar_state(), seq_py, jnp.asarray(sample_times(0, 2, 0.5))
    )
    np.testing.assert_allclose(report["controller_states"], sol.cs[-1], rtol=1e-12)
    np.testing.assert_allclose(report["total_objective"], sol.total_objective, rtol=1e-12)
    table = np.loadtxt(out, delimiter=",", skiprows=1)
    assert table.shape == (5, 1 + 50 + 5)  # the CSV's columns are unchanged
    np.testing.assert_allclose(table[:, 51:53], sol.us, rtol=1e-9)
