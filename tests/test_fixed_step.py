"""The opt-in fixed-step solve (``SolverOptions(step="fixed", dt=...)``): it agrees with the
adaptive solve, takes exactly its step count, and refuses bad settings in one line."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from distil_jax.closed_loop import SolverOptions, batch_objective, simulate
from distil_jax.closed_loop.options import _fixed_steps, pid_controller
from distil_jax.policy import MLPPolicy

HORIZON = 2.0
FIXED = SolverOptions(step="fixed", dt=0.025)


@pytest.fixture(scope="module")
def case(column):
    policy = MLPPolicy(column, jax.random.PRNGKey(42))
    z0s = jnp.stack([column.equimolar_state(0.45), column.equimolar_state(0.55)])
    noises = jnp.zeros((2, column.n_measurements))
    ds = jnp.stack([column.d_nominal, column.d_max])
    return policy, (z0s, noises, ds)


def test_fixed_step_objective_and_gradient_agree_with_adaptive(column, case):
    """On this tiny case (2 members, 2 min) dt = 0.025 gives J and its gradient within 1e-4
    relative of the adaptive solve (docs/simulation.md, "Fixed steps", for the 20-min figures)."""
    policy, batch = case
    params, static = eqx.partition(policy, eqx.is_inexact_array)

    def loss(p, opts):
        J, ok = batch_objective(column, eqx.combine(p, static), *batch, HORIZON, options=opts)
        return jnp.mean(J), (J, ok)

    vg = eqx.filter_jit(jax.value_and_grad(loss, has_aux=True))
    (_, (J_a, ok_a)), g_a = vg(params, SolverOptions())
    (_, (J_f, ok_f)), g_f = vg(params, FIXED)
    assert bool(jnp.all(ok_a)) and bool(jnp.all(ok_f))
    np.testing.assert_allclose(J_f, J_a, rtol=1e-4)
    flat = lambda g: jax.flatten_util.ravel_pytree(g)[0]
    assert float(jnp.linalg.norm(flat(g_f) - flat(g_a)) / jnp.linalg.norm(flat(g_a))) < 1e-4


def test_fixed_step_count_is_the_step_budget():
    """2 min at dt 0.3 → 7 equal steps of 2/7 min, and max_steps 7 (no unused checkpoint)."""
    controller, dt0, max_steps = _fixed_steps(pid_controller(SolverOptions()), 0.0, 2.0, 0.3, 144)
    assert isinstance(controller, diffrax.ConstantStepSize)
    assert (dt0, max_steps) == (pytest.approx(2.0 / 7), 7)
    assert _fixed_steps(controller, 0.0, 2.0, 0.5, 144)[1:] == (0.5, 4)  # dt divides the span


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(step="fixed"), "finite dt > 0"),
        (dict(step="fixed", dt=0.0), "finite dt > 0"),
        (dict(step="fixed", dt=-0.05), "finite dt > 0"),
        (dict(step="fixed", dt=float("nan")), "finite dt > 0"),
        (dict(step="fixed", dt=float("inf")), "finite dt > 0"),
        (dict(step="fixed", dt="0.05"), "finite dt > 0"),
        (dict(dt=0.05), "give it with step='fixed'"),
        (dict(step="constant", dt=0.05), "step must be 'adaptive' or 'fixed'"),
    ],
)
def test_bad_fixed_step_settings_raise_one_line(kwargs, match):
    with pytest.raises(ValueError, match=match) as err:
        SolverOptions(**kwargs)
    assert "\n" not in str(err.value)


def test_fixed_steps_refuse_solves_with_jumps(column, case):
    """A fixed step does not stop at a disturbance change or the cost start: refused."""
    policy, (z0s, _, _) = case
    with pytest.raises(ValueError, match="without jumps only") as err:
        simulate(column, policy, z0s[0], column.d_nominal, jnp.array([0.0, 1.0]), options=FIXED)
    assert "\n" not in str(err.value)


def test_default_options_are_unchanged():
    """The default stays the adaptive solve (committed objectives are pinned on it)."""
    opts = SolverOptions()
    assert opts.step == "adaptive" and opts.dt is None
    assert isinstance(opts.solver, diffrax.Bosh3) and (opts.rtol, opts.atol) == (1e-6, 1e-8)
