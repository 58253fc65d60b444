"""Plant–model mismatch (docs/mismatch.md): it changes the plant and never the model."""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import distil_jax as dj
from distil_jax import training as tr
from distil_jax.cli import main
from distil_jax.mismatch import PlantMembers
from distil_jax.policy_io import load_policy, save_training_result

SEQ = "t,F,zF,qF\n0,1,0.5,1\n0.6,1.1,0.5,1\n1,1.1,0.5,1\n"
HORIZON = 0.5


@pytest.fixture(scope="module")
def policy(column):
    return dj.MLPPolicy(column, jax.random.PRNGKey(0), width=8)


def _leaves(tree):
    return jax.tree_util.tree_leaves(eqx.filter(tree, eqx.is_array))


def test_apply_changes_the_plant_and_checks_names_shapes_and_values(column):
    true = dj.Mismatch(params={"alpha": 1.6, "M0": 0.6}).apply(column)
    assert float(true.alpha) == 1.6 and np.all(np.asarray(true.M0) == 0.6)
    assert float(column.alpha) == 1.75 and float(column.M0[0]) == 0.5  # the model is untouched
    z, u, d = column.initial_state(), column.u_nominal, column.d_nominal
    assert not np.allclose(true.rhs(z, u, d), column.rhs(z, u, d))
    for params, match in [
        ({"alpha_": 1.6}, "unknown plant parameter 'alpha_' of Column; a mismatch may change: "),
        ({"T_bL": 300.0}, "alpha, tau_L, lam, M0, L0, V0, D_s, B_s, K_D, K_B"),
        ({"alpha": 1.0}, "'alpha' must be finite and > 1.0"),
        ({"tau_L": 0.0}, "'tau_L' must be finite and > 0.0"),
        ({"M0": -0.1}, "'M0' must be finite and > 0.0"),
        ({"K_D": float("nan")}, "'K_D' must be finite"),
        ({"M0": np.ones(3)}, "M0's shape (25,)"),
    ]:
        with pytest.raises(ValueError, match=match.replace("(", r"\(").replace(")", r"\)")):
            dj.Mismatch(params=params).apply(column)
    with pytest.raises(ValueError, match="finite and > 0"):
        dj.Mismatch(gain=(1.1, -0.9))
    with pytest.raises(ValueError, match="3 factors; the plant has 2 inputs"):
        dj.Mismatch(gain=(1.1, 0.9, 1.0)).apply(column)
    with pytest.raises(ValueError, match="leading axis of 2 members"):
        dj.Mismatch(params={"alpha": 1.6}, members=2)


def test_per_member_plants_evaluate_each_member_with_its_own_parameters(column):
    batch = dj.Mismatch(params={"alpha": [1.6, 1.9], "tau_L": [0.063, 0.08]}, members=2)
    members = batch.apply(column)
    assert isinstance(members, PlantMembers) and members.n_members == 2
    z = jnp.stack([column.initial_state(), column.equimolar_state(0.3)], axis=1)
    u, d = jnp.stack([column.u_nominal] * 2, 1), jnp.stack([column.d_nominal] * 2, 1)
    for b in range(2):
        one = batch[b].apply(column)
        np.testing.assert_array_equal(
            members.rhs_batch(z, u, d)[:, b], one.rhs(z[:, b], u[:, b], d[:, b])
        )
    with pytest.raises(TypeError, match="one plant per member"):
        members.rhs(z[:, 0], u[:, 0], d[:, 0])


def test_closed_loop_functions_take_a_mismatch(column, policy):
    z0s = jnp.stack([column.initial_state()] * 2)
    etas, ds = jnp.zeros((2, column.n_measurements)), jnp.stack([column.d_nominal] * 2)
    # Member 0 is the nominal plant; member 1 has a gain error and another volatility.
    batch = dj.Mismatch(gain=[[1.0, 1.0], [1.1, 0.9]], params={"alpha": [1.75, 1.6]}, members=2)
    joint = eqx.filter_jit(dj.batch_objective)
    one = eqx.filter_jit(dj.trajectory_objective)
    J, ok = joint(column, policy, z0s, etas, ds, HORIZON, mismatch=batch)
    J_one = [
        one(column, policy, z0s[b], etas[b], ds[b], HORIZON, mismatch=batch[b])[0] for b in (0, 1)
    ]
    assert np.all(ok)
    np.testing.assert_allclose(J, J_one, rtol=1e-6)  # the joint ODE: each member its own plant
    assert abs(float(J[1] - J[0])) > 1e-4 * float(J[0])
    with pytest.raises(ValueError, match="given twice"):
        dj.trajectory_objective(
            column,
            policy,
            z0s[0],
            etas[0],
            ds[0],
            HORIZON,
            gain_error=[1.1, 0.9],
            mismatch=batch[1],
        )
    with pytest.raises(ValueError, match="one trajectory takes one mismatch"):
        dj.simulate(column, policy, z0s[0], ds[0], jnp.array([HORIZON]), mismatch=batch)
    with pytest.raises(ValueError, match="the mismatch has 2 members; the batch has 3"):
        dj.simulate_batch(
            column, policy, jnp.stack([z0s[0]] * 3), ds[0], jnp.array([1.0]), mismatch=batch
        )


def test_the_nmpc_keeps_its_model_while_the_plant_changes(column):
    pytest.importorskip("casadi")
    nmpc = dj.NMPC(column)
    z0, d = column.initial_state(), column.d_nominal
    runs = [
        dj.simulate_sampled(column, nmpc, d, z0, 0.5, mismatch=m)
        for m in (None, dj.Mismatch(params={"alpha": 1.5}))
    ]
    assert float(nmpc.plant.alpha) == 1.75  # the controller's model is the nominal column
    np.testing.assert_array_equal(runs[0].u_controller[0], runs[1].u_controller[0])
    assert not np.allclose(runs[0].z[1], runs[1].z[1], rtol=1e-6)


def test_training_over_sampled_mismatch_saves_the_distribution_and_resumes_exactly(
    column, tmp_path
):
    dist = dj.MismatchDistribution(
        gain_low=(0.9, 0.9), gain_high=(1.1, 1.1), params={"alpha": (1.6, 1.9)}
    )
    config = tr.preset("all", horizon=HORIZON, schedule=((3, 1),), width=8, mismatch=dist)
    assert tr.TrainingConfig.from_json(json.loads(json.dumps(config.to_json()))) == config
    assert "mismatch" not in tr.preset("all").to_json()  # nominal configs read as before
    states = jnp.stack([column.equimolar_state(x) for x in (0.3, 0.5, 0.7)])
    drawn = tr.make_training_data(column, config, states).mismatch.sample(jax.random.PRNGKey(1), 3)
    assert drawn.members == 3 and np.all((drawn.gain >= 0.9) & (drawn.gain <= 1.1))
    assert np.all((drawn.params["alpha"] >= 1.6) & (drawn.params["alpha"] <= 1.9))
    full = tr.train(column, config, states, seed=3, progress=False)
    ckpt = tmp_path / "run.ckpt"

    def stop(phase, i, loss):
        if i == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        tr.train(
            column,
            config,
            states,
            seed=3,
            progress=False,
            checkpoint_path=ckpt,
            checkpoint_every=1,
            callback=stop,
        )
    resumed = tr.train(
        column, config, states, seed=3, progress=False, checkpoint_path=ckpt, resume=True
    )
    assert all(
        np.array_equal(a, b)
        for a, b in zip(_leaves(resumed.policy), _leaves(full.policy), strict=True)
    )
    save_training_result(tmp_path / "pol", full)
    _, meta = load_policy(tmp_path / "pol", column)
    assert tr.TrainingConfig.from_json(meta["training_config"]).mismatch == dist
    with pytest.raises(ValueError, match="unknown plant parameter 'beta'"):
        tr.make_training_data(
            column, tr.preset("all", mismatch=dj.MismatchDistribution(params={"beta": 1.0})), states
        )


def _simulate(capsys, tmp_path, *extra):
    (tmp_path / "seq.csv").write_text(SEQ)
    argv = [
        "simulate",
        "--controller",
        "constant:2.564,3.065",
        "--disturbances",
        str(tmp_path / "seq.csv"),
        "--t-end",
        "1.0",
        "--force",
        "--out",
        str(tmp_path / "o.csv"),
    ]
    rc = main(argv + list(extra))
    out, err = capsys.readouterr()
    return rc, out, err


def test_cli_plant_param(tmp_path, capsys):
    for value, match in [
        ("beta=1", "unknown plant parameter 'beta'"),
        ("alpha=nan", "'alpha' must be finite"),
        ("alpha=0.9", "'alpha' must be finite and > 1.0"),
        ("alpha", "must be NAME=VALUE"),
        ("alpha=1.6,alpha=1.7", "each name once"),
    ]:
        rc, _, err = _simulate(capsys, tmp_path, "--plant-param", value)
        lines = err.strip().splitlines()
        assert rc == 2 and len(lines) == 1 and match in lines[0], err
        assert not (tmp_path / "o.csv").exists()
    rc, out, _ = _simulate(capsys, tmp_path)
    nominal = json.loads(out.splitlines()[-1])
    rc, out, _ = _simulate(
        capsys, tmp_path, "--plant-param", "alpha=1.5,tau_L=0.07", "--gain-error", "1.1,0.9"
    )
    report = json.loads(out.splitlines()[-1])
    assert rc == 0 and report["gain_error"] == [1.1, 0.9] and nominal["mismatch"] is None
    assert report["mismatch"] == {"gain": [1.1, 0.9], "params": {"alpha": 1.5, "tau_L": 0.07}}
    assert report["total_objective"] != pytest.approx(nominal["total_objective"], rel=1e-6)
