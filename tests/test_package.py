"""Packaging contracts: the public surface, the CLI entry point, the JAX core without CasADi."""

import json
import subprocess
import sys

import distil_jax as dj


def _run(*args):
    return subprocess.run(
        [sys.executable, "-m", "distil_jax.cli", *args], capture_output=True, text=True, timeout=300
    )


def test_core_does_not_import_casadi():
    code = (
        "import sys, distil_jax as dj; dj.Column().rhs(dj.Column().equimolar_state(), "
        "dj.Column().u_nominal, dj.Column().d_nominal); print('casadi' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_public_names_resolve():
    for name in dj.__all__:
        assert getattr(dj, name) is not None, name


def test_float64_is_on():
    import jax.numpy as jnp

    assert dj.Column().rhs(jnp.ones(50) * 0.5, jnp.ones(2), jnp.ones(3)).dtype == jnp.float64


def test_cli_help_and_version():
    out = _run("--help")
    assert out.returncode == 0
    for cmd in ("simulate", "train", "region", "reproduce", "steady-state"):
        assert cmd in out.stdout
    out = _run("--version")
    assert out.returncode == 0 and dj.__version__ in out.stdout


def test_cli_steady_state_and_one_line_error():
    out = _run("steady-state")
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert abs(res["x_bottom"] - 0.0087) < 1e-4 and abs(res["x_top"] - 0.9893) < 1e-4
    out = _run("steady-state", "--u", "2.7")
    assert out.returncode == 2
    assert "--u must be 2 comma-separated finite numbers" in out.stderr
    assert "Traceback" not in out.stderr


def test_atomic_write_leaves_no_partial_file_and_usual_mode(tmp_path):
    import os
    import stat

    import pytest

    from distil_jax._io import atomic_file, atomic_write

    target = tmp_path / "sub" / "out.txt"
    atomic_write(target, "first")
    assert target.read_text() == "first"
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~mask
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_file(target) as f:
            f.write(b"half")
            raise RuntimeError("boom")
    assert target.read_text() == "first"  # untouched
    assert sorted(p.name for p in target.parent.iterdir()) == ["out.txt"]  # no temp file left
    with pytest.raises(FileNotFoundError, match="does not exist"):
        atomic_write(tmp_path / "missing" / "x.txt", "x", make_dirs=False)


def test_modules_and_functions_stay_small():
    # The layout's contract (docs/architecture.md): no module over ~500 lines, no function over
    # ~80, so that each concept can be read on its own.
    import ast
    import pathlib

    root = pathlib.Path(dj.__file__).parent
    too_long = []
    for path in sorted(root.rglob("*.py")):
        source = path.read_text()
        if source.count("\n") > 520:
            too_long.append(f"{path.relative_to(root)}: {source.count(chr(10))} lines")
        for node in ast.walk(ast.parse(source)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                n = node.end_lineno - node.lineno + 1
                if n > 85:
                    too_long.append(f"{path.relative_to(root)}:{node.lineno} {node.name}: {n}")
    assert not too_long, too_long
