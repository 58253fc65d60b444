"""The diffrax closed loop: gradients, batching, discontinuities, sampled data, failures."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from distil_jax.closed_loop import (
    SolverOptions,
    batch_objective,
    plant_vector_field,
    simulate,
    simulate_batch,
    simulate_sampled,
    trajectory_objective,
)
from distil_jax.controllers import ConstantController
from distil_jax.disturbances import DisturbanceSequence
from distil_jax.errors import SolverFailure
from distil_jax.measurements import NoiseModel
from distil_jax.policy import AbstractPolicy, MLPPolicy, policy_with_params, trainable_params

# A tight reference: a 5th-order pair (the default Bosh3 is 3rd order) at small tolerances.
TIGHT = SolverOptions(solver=diffrax.Tsit5(), rtol=1e-10, atol=1e-12, max_steps=8192)


@pytest.fixture(scope="module")
def policy(column):
    return MLPPolicy(column, jax.random.PRNGKey(42))


@pytest.fixture(scope="module")
def sequence():
    return DisturbanceSequence(
        jnp.array([0.0, 1.3, 2.2, 3.0]),
        jnp.array([[1.0, 0.5, 1.0], [1.15, 0.5, 1.0], [1.15, 0.43, 0.9], [1.15, 0.43, 0.9]]),
    )


def test_gradient_matches_central_finite_differences(column, policy):
    """Reverse mode through the solver vs central differences along random directions."""
    z0 = column.equimolar_state(0.45)
    eta = NoiseModel(column).sample(jax.random.PRNGKey(1))
    d = jnp.array([1.1, 0.45, 0.9])
    params, static = eqx.partition(policy, eqx.is_inexact_array)

    @eqx.filter_jit
    def J(p):
        return trajectory_objective(column, eqx.combine(p, static), z0, eta, d, 1.0, options=TIGHT)[
            0
        ]

    grad = eqx.filter_grad(J)(params)
    h = 1e-4
    for i in range(3):
        k = jax.random.PRNGKey(10 + i)
        v = jax.tree_util.tree_map(lambda x, k=k: jax.random.normal(k, x.shape), params)
        plus = jax.tree_util.tree_map(lambda a, b: a + h * b, params, v)
        minus = jax.tree_util.tree_map(lambda a, b: a - h * b, params, v)
        fd = (J(plus) - J(minus)) / (2 * h)
        leaves = zip(jax.tree_util.tree_leaves(grad), jax.tree_util.tree_leaves(v), strict=True)
        ad = sum(jnp.vdot(a, b) for a, b in leaves)
        assert abs(float(fd)) > 1e-6  # a real, non-trivial derivative
        np.testing.assert_allclose(float(ad), float(fd), rtol=1e-4)


VMAP = SolverOptions(batching="vmap")


def _batch_case(column):
    z0s = jnp.stack([column.equimolar_state(x) for x in (0.5, 0.45, 0.55)])
    noise = NoiseModel(column).sample(jax.random.PRNGKey(2), (3,))
    ds = jnp.array([[1.0, 0.5, 1.0], [0.8, 0.6, 0.8], [1.2, 0.4, 0.95]])
    return z0s, noise, ds


def test_batch_equals_loop(column, policy):
    """batching="vmap": every member is its own solve, equal to a loop of single ones."""
    z0s, noise, ds = _batch_case(column)
    ts = jnp.linspace(0.0, 3.0, 7)
    batch = simulate_batch(column, policy, z0s, ds, ts, noise=noise, cost_start=1.0, options=VMAP)
    assert batch.zs.shape == (3, 7, 50) and batch.ok.shape == (3,)
    for b in range(3):
        one = simulate(column, policy, z0s[b], ds[b], ts, noise=noise[b], cost_start=1.0)
        for name in ("zs", "us", "objective", "cumulative"):
            np.testing.assert_allclose(
                getattr(batch, name)[b], getattr(one, name), rtol=1e-10, atol=1e-14
            )
    # Members differ (the batch really is over the inputs).
    assert not np.allclose(batch.objective[0], batch.objective[1])


def test_joint_batch_is_as_accurate_as_single_solves(column, policy):
    """batching="joint" (the default): one ODE, one step size that satisfies every member, so
    each member is within the tolerance of a tight reference, as a single solve is."""
    z0s, noise, ds = _batch_case(column)
    ts = jnp.linspace(0.0, 3.0, 7)
    joint = simulate_batch(column, policy, z0s, ds, ts, noise=noise, cost_start=1.0)
    assert joint.zs.shape == (3, 7, 50) and joint.ok.shape == (3,) and bool(joint.ok.all())
    singles = [
        int(simulate(column, policy, z0s[b], ds[b], ts, noise=noise[b], cost_start=1.0).num_steps)
        for b in range(3)
    ]
    assert int(joint.num_steps[0]) >= max(singles)  # the most demanding member sets the steps
    for b in range(3):
        ref = simulate(
            column, policy, z0s[b], ds[b], ts, noise=noise[b], cost_start=1.0, options=TIGHT
        )
        for name in ("zs", "us", "objective", "cumulative"):
            np.testing.assert_allclose(
                getattr(joint, name)[b], getattr(ref, name), rtol=1e-5, atol=1e-9
            )
    # The training loss's batch: joint and vmap agree to the tolerance, a batch of one is exact.
    J, ok = batch_objective(column, policy, z0s, noise, ds, 2.0)
    Jv, okv = batch_objective(column, policy, z0s, noise, ds, 2.0, options=VMAP)
    assert bool(ok.all()) and bool(okv.all())
    np.testing.assert_allclose(J, Jv, rtol=1e-6)
    for b in range(3):
        Jb, _ = trajectory_objective(column, policy, z0s[b], noise[b], ds[b], 2.0)
        np.testing.assert_allclose(Jv[b], Jb, rtol=1e-12)
        J1, _ = batch_objective(
            column, policy, z0s[b : b + 1], noise[b : b + 1], ds[b : b + 1], 2.0
        )
        np.testing.assert_allclose(J1[0], Jb, rtol=1e-12)


def test_joint_gradient_matches_vmap_gradient(column, policy):
    z0s, noise, ds = _batch_case(column)
    params, static = eqx.partition(policy, eqx.is_inexact_array)

    def loss(p, opts):
        J, _ = batch_objective(column, eqx.combine(p, static), z0s, noise, ds, 1.0, options=opts)
        return jnp.mean(J)

    gj = eqx.filter_jit(jax.grad(loss))(params, SolverOptions())
    gv = eqx.filter_jit(jax.grad(loss))(params, VMAP)
    flat = lambda g: np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(g)])
    assert np.linalg.norm(flat(gv)) > 1e-6
    np.testing.assert_allclose(flat(gj), flat(gv), rtol=0, atol=1e-6 * np.abs(flat(gv)).max())


def test_training_objective_is_the_simulated_objective(column, policy):
    z0 = column.equimolar_state(0.45)
    eta = NoiseModel(column).sample(jax.random.PRNGKey(3))
    d = jnp.array([0.9, 0.55, 1.0])
    J, ok = trajectory_objective(column, policy, z0, eta, d, 2.0)
    sol = simulate(column, policy, z0, d, jnp.array([0.0, 2.0]), noise=eta, cost_start=None)
    assert bool(ok)
    np.testing.assert_allclose(J, sol.total_objective, rtol=1e-10)
    np.testing.assert_allclose(sol.cumulative_objective, sol.total_objective, rtol=1e-12)
    # The running cost is the integral of the stage cost at the applied inputs.
    assert float(J) > 0


def test_disturbance_jumps_are_known_discontinuities(column, policy, sequence):
    """A run through the sequence equals piecewise solves restarted at each change."""
    z0 = column.equimolar_state()
    ts = jnp.array([0.0, 1.3, 2.2, 3.0])
    sol = simulate(column, policy, z0, sequence, ts, cost_start=None, options=TIGHT)
    z = z0
    for k in range(3):
        d = sequence.values[k]
        piece = simulate(
            column,
            policy,
            z,
            d,
            jnp.array([ts[k], ts[k + 1]]),
            t0=float(ts[k]),
            cost_start=None,
            options=TIGHT,
        )
        z = piece.zs[-1]
        np.testing.assert_allclose(sol.zs[k + 1], z, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(sol.ds, sequence.values, rtol=0)


def test_sampled_policy_scan_equals_python_loop(column, policy, sequence):
    """The jitted lax.scan path and the Python-controller path share the plant code."""

    class AsPython:
        def reset(self):
            self.calls, self.seen = 0, []

        def __call__(self, t, z, y, d):
            self.calls += 1
            self.seen.append((t, d))
            return np.asarray(policy(jnp.asarray(y)))

    eta = NoiseModel(column).sample(jax.random.PRNGKey(4))
    g = jnp.array([1.1, 0.9])
    kw = dict(dt=0.5, noise=eta, gain_error=g, cost_start=1.0)
    a = simulate_sampled(column, policy, sequence, column.equimolar_state(), 3.0, **kw)
    ctrl = AsPython()
    b = simulate_sampled(column, ctrl, sequence, column.equimolar_state(), 3.0, **kw)
    assert ctrl.calls == 7
    # The controller gets d(t) of each sample, the new value at a change time.
    for t, d in ctrl.seen:
        np.testing.assert_array_equal(d, np.asarray(sequence(t)))
    np.testing.assert_allclose(a.t, np.arange(0, 3.01, 0.5))
    for name in ("z", "u", "u_controller", "d", "objective", "cumulative"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(a.u, a.u_controller * np.asarray(g), rtol=1e-14)
    # Cumulative objective counts from cost_start (t = 1.0 is row 2).
    np.testing.assert_allclose(
        a.cumulative_objective, a.total_objective - a.objective[2], rtol=1e-8
    )
    assert a.stats["num_steps"].shape == (6,) and np.all(a.stats["num_steps"] > 0)
    # The input is held over each sample: the sampled run differs from the continuous one.
    cont = simulate(
        column,
        policy,
        column.equimolar_state(),
        sequence,
        jnp.asarray(a.t),
        noise=eta,
        gain_error=g,
        cost_start=1.0,
    )
    assert not np.allclose(cont.zs, a.z, rtol=1e-6)
    np.testing.assert_allclose(cont.zs, a.z, rtol=0.05)


def test_sampled_constant_controller_and_short_last_interval(column):
    seq = DisturbanceSequence.constant(column.d_nominal, 1.25)
    res = simulate_sampled(
        column, ConstantController(column.u_nominal), seq, column.steady_state(), cost_start=None
    )
    np.testing.assert_allclose(res.t, [0.0, 0.5, 1.0, 1.25])
    np.testing.assert_allclose(res.u, np.tile(np.asarray(column.u_nominal), (4, 1)))
    # At the steady state with nominal inputs nothing moves; the cost rate is constant.
    np.testing.assert_allclose(res.z, np.tile(np.asarray(column.steady_state()), (4, 1)), atol=1e-8)
    rate = float(column.stage_cost(column.steady_state(), column.u_nominal))
    np.testing.assert_allclose(res.total_objective, 1.25 * rate, rtol=1e-6)


def test_plant_vector_field_is_the_column(column):
    z = column.equimolar_state()
    u, d = column.u_nominal, column.d_nominal
    y = jnp.concatenate([z, jnp.zeros(2)])
    f = plant_vector_field(column, y, u, d, 3.0, 15.0)
    np.testing.assert_array_equal(f[:50], column.rhs(z, u, d))
    assert float(f[50]) == float(column.stage_cost(z, u)) and float(f[51]) == 0.0


class _NanWhenLarge(AbstractPolicy):
    """The policy, but NaN inputs once the first measurement exceeds 10 (a member whose
    solve fails, with inputs that pass the entry checks)."""

    selection: object
    inner: MLPPolicy

    def __call__(self, y):
        return jnp.where(y[0] > 10.0, jnp.nan, 1.0) * self.inner(y)


def test_failures_are_reported_per_member(column, policy):
    z0s = jnp.stack([column.equimolar_state()] * 3)
    noise = jnp.zeros((3, 30)).at[1, 0].set(100.0)
    policy = _NanWhenLarge(policy.selection, policy)
    ts = jnp.array([0.0, 1.0])
    sol = simulate_batch(
        column, policy, z0s, column.d_nominal, ts, noise=noise, throw=False, options=VMAP
    )
    np.testing.assert_array_equal(sol.ok, [True, False, True])
    with pytest.raises(SolverFailure, match=r"1 of 3 trajectories \(batch indices \[1\]\)"):
        simulate_batch(column, policy, z0s, column.d_nominal, ts, noise=noise, options=VMAP)
    # Joint batching: the batch is one solve, so the bad member fails it for all, and the error
    # says so and how to find the member.
    sol = simulate_batch(column, policy, z0s, column.d_nominal, ts, noise=noise, throw=False)
    np.testing.assert_array_equal(sol.ok, [False, False, False])
    with pytest.raises(SolverFailure, match=r"3 of 3 .*batching='joint'.*batching='vmap'"):
        simulate_batch(column, policy, z0s, column.d_nominal, ts, noise=noise)
    J, ok = batch_objective(column, policy, z0s, noise, jnp.tile(column.d_nominal, (3, 1)), 1.0)
    np.testing.assert_array_equal(ok, [False, False, False])
    with pytest.raises(SolverFailure, match="maximum number of solver steps"):
        simulate(
            column,
            policy,
            z0s[0],
            column.d_nominal,
            jnp.array([0.0, 5.0]),
            options=SolverOptions(max_steps=5),
        )
    J, ok = trajectory_objective(column, policy, z0s[0], noise[1], column.d_nominal, 1.0)
    assert not bool(ok)


def test_custom_policy_in_the_loop(column, make_proportional):
    from distil_jax.measurements import select_measurements
    from distil_jax.policy import AbstractPolicy

    class Const(AbstractPolicy):
        selection: object
        u: jax.Array

        def __call__(self, y):
            return self.u + 0.0 * self.selection(y).sum()

    p = Const(select_measurements(column, ["T1"]), column.u_nominal)
    sol = simulate(column, p, column.steady_state(), column.d_nominal, jnp.array([0.0, 1.0]))
    np.testing.assert_allclose(sol.zs[-1], column.steady_state(), atol=1e-8)

    # A custom policy has only __call__: the joint batch solve uses the default batch form
    # (vmap over the members' columns) and agrees with per-member solves.
    q = make_proportional(["T5", "T21"], [0.5, -0.5])
    z0s = jnp.stack([column.steady_state(), column.equimolar_state()])
    ts = jnp.linspace(0.0, 3.0, 4)
    runs = [
        simulate_batch(column, q, z0s, column.d_nominal, ts, options=SolverOptions(batching=b))
        for b in ("joint", "vmap")
    ]
    np.testing.assert_allclose(runs[0].zs, runs[1].zs, rtol=0, atol=1e-6)
    np.testing.assert_allclose(runs[0].us, runs[1].us, rtol=0, atol=1e-6)
    assert np.ptp(np.asarray(runs[0].us[1]), axis=0).min() > 1e-3  # the measurements act


def test_unphysical_inputs_are_named_before_the_solve(column, policy):
    # A NaN or an impossible value is named at once, not reported as a failed solve.
    z0 = column.equimolar_state()
    ts = jnp.array([0.0, 1.0])
    d = column.d_nominal
    run = lambda **kw: simulate(  # noqa: E731
        column, policy, kw.pop("z0", z0), kw.pop("d", d), ts, **kw
    )
    for kw, match in (
        ({"z0": z0.at[3].set(jnp.nan)}, "z0 must be finite"),
        ({"z0": z0.at[3].set(1.2)}, r"compositions x_1..x_n must lie in \[0, 1\].*x_4 = 1.2"),
        ({"z0": z0.at[30].set(-0.1)}, r"holdups M_1..M_n must be > 0.*M_6 = -0.1"),
        ({"d": jnp.array([1.0, 1.5, 1.0])}, r"zF = 1.5 .*physical range \[0.0, 1.0\]"),
        ({"d": jnp.array([-1.0, 0.5, 1.0])}, r"F = -1.0"),
        ({"d": jnp.array([1.0, jnp.nan, 1.0])}, "zF = nan"),
        ({"noise": jnp.zeros(30).at[2].set(jnp.inf)}, "noise must be finite"),
        ({"gain_error": jnp.array([1.1, 0.0])}, "gain_error must be finite and > 0"),
        ({"cost_start": float("nan")}, "cost_start must be a time in minutes; got nan"),
        ({"t0": float("nan")}, "t0 must be a finite time in minutes"),
    ):
        with pytest.raises(ValueError, match=match):
            run(**kw)
    with pytest.raises(ValueError, match=r"DisturbanceSequence values must be finite"):
        DisturbanceSequence(jnp.array([0.0, 5.0]), jnp.array([[1.0, jnp.nan, 1.0]] * 2))
    # A sequence holds any numbers; the plant names what is unphysical where it is used.
    bad_seq = DisturbanceSequence(jnp.array([0.0, 5.0]), jnp.array([[1.0, 2.0, 1.0]] * 2))
    with pytest.raises(ValueError, match=r"disturbances: zF = 2.0 \(row 0\)"):
        simulate(column, policy, z0, bad_seq, ts)
    with pytest.raises(ValueError, match=r"the disturbance sequence has 2 disturbances"):
        simulate(column, policy, z0, DisturbanceSequence([0.0, 5.0], [[1.0, 0.5]] * 2), ts)
    with pytest.raises(ValueError, match=r"disturbances: qF = 1.5 \(row 1\)"):
        simulate_batch(column, policy, jnp.stack([z0, z0]), jnp.array([d, [1.0, 0.5, 1.5]]), ts)
    with pytest.raises(ValueError, match="z0: holdups"):
        simulate_sampled(column, policy, d, z0.at[49].set(0.0), 1.0)
    with pytest.raises(ValueError, match="zF = 1.5"):
        simulate_sampled(column, policy, jnp.array([1.0, 1.5, 1.0]), z0, 1.0)
    with pytest.raises(ValueError, match="z0 must be finite"):
        trajectory_objective(column, policy, z0.at[0].set(jnp.nan), jnp.zeros(30), d, 1.0)
    # Every member of a batch is checked, not only the first.
    z0s, etas, ds = jnp.stack([z0, z0.at[3].set(1.2)]), jnp.zeros((2, 30)), jnp.stack([d, d])
    with pytest.raises(ValueError, match="z0: compositions .*state 1 has x_4"):
        batch_objective(column, policy, z0s, etas, ds, 1.0)
    with pytest.raises(ValueError, match=r"ds: zF = 1.5 \(row 1\)"):
        batch_objective(column, policy, z0s.at[1].set(z0), etas, ds.at[1, 1].set(1.5), 1.0)
    # Traced inputs are not checked (training's jitted loss): the solve reports the failure.
    J, ok = jax.jit(lambda z: trajectory_objective(column, policy, z, jnp.zeros(30), d, 1.0))(
        z0.at[0].set(jnp.nan)
    )
    assert not bool(ok)


def test_bad_inputs_raise(column, policy):
    z0 = column.equimolar_state()
    ts = jnp.array([0.0, 1.0])
    with pytest.raises(ValueError, match=r"z0s must have shape \(B, 50\)"):
        simulate_batch(column, policy, jnp.zeros((2, 49)), column.d_nominal, ts)
    with pytest.raises(ValueError, match=r"z0s must have shape \(B, 50\) with B >= 1"):
        simulate_batch(column, policy, jnp.zeros((0, 50)), column.d_nominal, ts)
    with pytest.raises(ValueError, match="ts must be finite, non-decreasing"):
        simulate(column, policy, z0, column.d_nominal, jnp.array([0.0, 2.0, 1.0]))
    with pytest.raises(ValueError, match="horizon must be > 0"):
        simulate(column, policy, z0, column.d_nominal, jnp.array([0.0]))
    with pytest.raises(ValueError, match="horizon must be > 0"):
        trajectory_objective(column, policy, z0, jnp.zeros(30), column.d_nominal, 0.0)
    with pytest.raises(ValueError, match="batching must be 'joint' or 'vmap'; got 'pmap'"):
        SolverOptions(batching="pmap")
    with pytest.raises(ValueError, match="pcoeff must be >= 0 and icoeff > 0"):
        SolverOptions(icoeff=0.0)
    z0s = jnp.stack([z0, z0])
    with pytest.raises(ValueError, match=r"noises and ds must have shapes \(2, 30\) and \(2, 3\)"):
        batch_objective(column, policy, z0s, jnp.zeros((2, 30)), jnp.zeros((3, 3)), 1.0)
    with pytest.raises(ValueError, match=r"z0s must have shape \(B, 50\)"):
        batch_objective(column, policy, z0, jnp.zeros((1, 30)), jnp.zeros((1, 3)), 1.0)
    with pytest.raises(ValueError, match="horizon must be > 0"):
        batch_objective(column, policy, z0s, jnp.zeros((2, 30)), jnp.zeros((2, 3)), -1.0)
    with pytest.raises(ValueError, match=r"noise must have shape \(1, 30\)"):
        simulate(column, policy, z0, column.d_nominal, ts, noise=jnp.zeros(29))
    with pytest.raises(ValueError, match="disturbances must be"):
        simulate(column, policy, z0, jnp.zeros(2), ts)
    with pytest.raises(ValueError, match="sample time dt must be > 0"):
        simulate_sampled(column, policy, column.d_nominal, z0, 1.0, dt=0.0)
    with pytest.raises(ValueError, match="t_end must be finite and > t0"):
        simulate_sampled(column, policy, column.d_nominal, z0, -1.0)
    with pytest.raises(ValueError, match="t_end is required"):
        simulate_sampled(column, policy, column.d_nominal, z0)
    with pytest.raises(TypeError, match="SampledController"):
        simulate_sampled(column, object(), column.d_nominal, z0, 1.0)

    class Bad:
        def __init__(self, u):
            self.u = u

        def reset(self):
            pass

        def __call__(self, t, z, y, d):
            return self.u

    with pytest.raises(ValueError, match="outside the input bounds"):
        simulate_sampled(column, Bad(np.array([3.5, 1.0])), column.d_nominal, z0, 1.0)
    with pytest.raises(ValueError, match=r"expected 2 finite inputs \[LT, VB\]"):
        simulate_sampled(column, Bad(np.array([1.0, np.nan])), column.d_nominal, z0, 1.0)
    # Unused import guard: the diffrax result enum is what `result` holds.
    assert diffrax.RESULTS.successful is not None
    assert policy_with_params(policy, trainable_params(policy)) is not None
