"""Shared test set-up: float64 on (importing distil_jax does it), seeded keys, the columns, a
user-written policy."""

import jax
import jax.numpy as jnp
import pytest

import distil_jax  # (importing it turns on jax_enable_x64)


class Proportional(distil_jax.AbstractPolicy):
    """A policy as a user would write one: only ``selection`` and ``__call__`` (u⁰ plus a
    proportional term on the selected scaled temperatures, clipped to the input bounds)."""

    selection: object
    gain: jax.Array
    u_nominal: jax.Array
    u_max: jax.Array

    def __call__(self, y):
        t = self.selection(y)
        return jnp.clip(self.u_nominal + self.gain * (t - 0.5), 0.0, self.u_max)


@pytest.fixture
def make_proportional(column):
    """``make_proportional(names, gain)``: a :class:`Proportional` policy on ``names``."""
    from distil_jax.measurements import select_measurements

    def make(names, gain) -> Proportional:
        return Proportional(
            select_measurements(column, names), jnp.asarray(gain), column.u_nominal, column.u_max
        )

    return make


@pytest.fixture
def key():
    return jax.random.PRNGKey(20261212)


@pytest.fixture(scope="session")
def column():
    return distil_jax.Column()


@pytest.fixture(scope="session")
def column_a():
    """Skogestad's column A (41 stages)."""
    return distil_jax.Column(
        n_stages=41, feed_stage=21, alpha=1.5, LT_nominal=2.70629, VB_nominal=3.20629
    )


@pytest.fixture(scope="session")
def quick_study(tmp_path_factory):
    """``distil-jax reproduce --quick --workers 2`` run once per test session (through the real
    CLI)."""
    import json
    import subprocess
    import sys

    out = tmp_path_factory.mktemp("quick") / "study"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "distil_jax.cli",
            "reproduce",
            "--quick",
            "--out",
            str(out),
            "--no-progress",
            "--workers",
            "2",  # test_reproduce reruns part of it with workers=1: the same results
        ],
        capture_output=True,
        text=True,
        timeout=1800,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    return out, summary


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist's ``--dist loadgroup`` (the README's test command), a test that names
    no ``xdist_group`` of its own runs on the worker of the rest of its module. JAX compiles per
    process, and a module's tests mostly run the same programs (the same plant, policy shapes,
    horizons): on one worker the second test reuses what the first compiled."""
    for item in items:
        if not any(item.iter_markers("xdist_group")):
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::")[0]))
