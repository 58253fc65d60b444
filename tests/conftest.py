"""Shared test set-up: float64 on (importing distil_jax does it), seeded keys, tree comparison."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import distil_jax  # noqa: F401  (turns on jax_enable_x64)


def tree_allclose(a, b, *, rtol=1e-10, atol=1e-12) -> bool:
    """True if two PyTrees have the same structure and all array leaves are close."""
    la, ta = jax.tree_util.tree_flatten(eqx.filter(a, eqx.is_array))
    lb, tb = jax.tree_util.tree_flatten(eqx.filter(b, eqx.is_array))
    if ta != tb:
        return False
    return all(
        jnp.shape(x) == jnp.shape(y) and bool(np.allclose(x, y, rtol=rtol, atol=atol))
        for x, y in zip(la, lb, strict=True)
    )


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
    """``distil-jax reproduce --quick`` run once per test session (through the real CLI)."""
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
        ],
        capture_output=True,
        text=True,
        timeout=1800,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    return out, summary
