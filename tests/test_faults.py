"""Faults a careful user and a hostile environment cause (issue 21): processes killed at chosen
points, tampered files, two writers of one output, outputs that cannot be written."""

import errno
import json
import os
import signal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _processes import python_process, wait_for

from distil_jax import closed_loop
from distil_jax._io import atomic_write, check_output_dir, check_writable, output_lock
from distil_jax.cli import main
from distil_jax.errors import UserInputError
from distil_jax.policy import MLPPolicy
from distil_jax.policy_io import load_policy, policy_status, save_policy

SEQ = "t,F,zF,qF\n0,1,0.5,1\n1.2,1.1,0.5,1\n2.1,1.1,0.45,0.9\n3,1.1,0.45,0.9\n"


@pytest.fixture
def seq_csv(tmp_path):
    p = tmp_path / "seq.csv"
    p.write_text(SEQ)
    return p


@pytest.fixture
def policy(column):
    p = MLPPolicy(column, jax.random.PRNGKey(3), names=["T5", "T10", "T16", "T21"], width=8)
    return eqx.tree_at(lambda q: q.H, p, jnp.array([0.5, -1.25, 2.0, 0.003]))


def _simulate_argv(seq_csv, out, controller="constant:2.5,3.0", *more):
    return ["simulate", "--controller", controller, "--disturbances", str(seq_csv)] + [
        "--out",
        str(out),
        *more,
    ]


def _one_line_error(rc, err, match):
    assert rc == 2
    lines = [line for line in err.strip().splitlines() if line]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert match in lines[0], lines[0]


# ----------------------------------------------------------------------------------------------
# Item 5: every output location is checked before the work.


@pytest.fixture
def no_simulation(monkeypatch):
    """Fail the test if a closed-loop run starts."""

    def never(*args, **kwargs):
        raise AssertionError("the simulation ran before the output was checked")

    monkeypatch.setattr(closed_loop, "simulate_sampled", never)
    monkeypatch.setattr(closed_loop, "simulate", never)


@pytest.mark.parametrize("out", ["/proc/x.csv", "/sys/x.csv"])
def test_simulate_to_an_unwritable_place_fails_before_the_run(seq_csv, capsys, no_simulation, out):
    rc = main(_simulate_argv(seq_csv, out))
    _one_line_error(rc, capsys.readouterr().err, "--out: cannot write in")


@pytest.mark.parametrize(
    "argv",
    [
        ["train", "--preset", "sel", "--out", "/proc/p"],
        ["region", "--out", "/sys/kernel/region"],
        ["reproduce", "--out", "/proc/study"],
    ],
)
def test_every_command_checks_its_output_location_first(capsys, argv):
    _one_line_error(main(argv), capsys.readouterr().err, "cannot write in")


def test_a_full_disk_is_refused_before_the_work(tmp_path, monkeypatch):
    real_write = os.write

    def full(fd, data):
        if os.readlink(f"/proc/self/fd/{fd}").startswith(str(tmp_path)):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write(fd, data)

    monkeypatch.setattr(os, "write", full)
    with pytest.raises(UserInputError, match=r"^out: cannot write in .*No space left on device"):
        check_writable(tmp_path)
    with pytest.raises(UserInputError, match="No space left on device"):
        check_output_dir(tmp_path / "study" / "sub", what="out")
    assert list(tmp_path.iterdir()) == []  # no probe file left


def _fail_writes_of(prefix: str, monkeypatch):
    """Make os.fsync of the temporary files of ``prefix``'s atomic writes fail: a full disk."""
    real_fsync = os.fsync

    def full(fd):
        name = os.path.basename(os.readlink(f"/proc/self/fd/{fd}"))
        if name.startswith(f".{os.path.basename(prefix)}.") and name.endswith(".tmp"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_fsync(fd)

    monkeypatch.setattr(os, "fsync", full)


def test_a_failed_write_keeps_the_previous_good_file(tmp_path, monkeypatch):
    target = tmp_path / "a.csv"
    atomic_write(target, "good\n")
    _fail_writes_of(str(target), monkeypatch)
    with pytest.raises(UserInputError, match=r"could not write .*a.csv: No space left on dev"):
        atomic_write(target, "new\n")
    assert target.read_text() == "good\n"
    assert [p.name for p in tmp_path.iterdir()] == ["a.csv"]  # no temporary file left


def test_simulate_on_a_disk_that_fills_during_the_run_keeps_the_old_csv(
    tmp_path, seq_csv, capsys, monkeypatch
):
    out = tmp_path / "out.csv"
    out.write_text("previous good output\n")
    _fail_writes_of(str(out), monkeypatch)  # the probe passes; the CSV's own write fails
    rc = main(_simulate_argv(seq_csv, out, "constant:2.5,3.0", "--force"))
    _one_line_error(rc, capsys.readouterr().err, "No space left on device; any previous file")
    assert out.read_text() == "previous good output\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.csv", "seq.csv"]


# ----------------------------------------------------------------------------------------------
# Item 4: one writer per output.


def test_the_lock_names_its_holder_and_goes_with_the_block(tmp_path):
    out = tmp_path / "o.csv"
    with output_lock(out, what="--out") as lock_path:
        assert open(lock_path).read() == f"{os.getpid()}\n"
        with pytest.raises(
            UserInputError, match=rf"being written by another run \(pid {os.getpid()};"
        ):
            with output_lock(out, what="--out"):
                pass
    assert not os.path.exists(lock_path)
    with output_lock(out):  # free again
        pass


def test_a_lock_left_by_a_killed_process_does_not_block(tmp_path):
    out = tmp_path / "o.csv"
    holder = python_process(
        """
        import sys, time
        from distil_jax._io import output_lock
        with output_lock(sys.argv[1]):
            open(sys.argv[1] + ".held", "w").close()
            time.sleep(600)
        """,
        out,
    )
    wait_for(f"{out}.held", holder)
    with pytest.raises(UserInputError, match=f"pid {holder.pid};"):
        with output_lock(out):
            pass
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    assert os.path.exists(f"{out}.lock")  # left behind, with a dead pid in it
    with output_lock(out):
        pass
    assert not os.path.exists(f"{out}.lock")


# The first `distil-jax simulate`, made to wait inside its run (after its checks, holding the
# lock) until the test lets it go.
_WAITING_SIMULATE = """
    import os, sys, time
    from distil_jax import closed_loop
    from distil_jax.cli import main

    real = closed_loop.simulate_sampled

    def waiting(*args, **kwargs):
        open(sys.argv[1] + ".running", "w").close()
        while not os.path.exists(sys.argv[1] + ".go"):
            time.sleep(0.05)
        return real(*args, **kwargs)

    closed_loop.simulate_sampled = waiting
    sys.exit(main(sys.argv[2:]))
"""


def test_a_second_simulate_to_the_same_out_is_refused_while_the_first_runs(
    tmp_path, seq_csv, column
):
    out = tmp_path / "out.csv"
    first = python_process(
        _WAITING_SIMULATE, out, *_simulate_argv(seq_csv, out, "constant:2.5,3.0")
    )
    wait_for(f"{out}.running", first)
    second = python_process(
        "import sys; from distil_jax.cli import main; sys.exit(main(sys.argv[1:]))",
        *_simulate_argv(seq_csv, out, "constant:2.7,3.2", "--force"),
    )
    _, err = second.communicate(timeout=300)
    _one_line_error(second.returncode, err, f"being written by another run (pid {first.pid};")
    assert not out.exists()  # the second wrote nothing
    open(f"{out}.go", "w").close()
    stdout, err = first.communicate(timeout=300)
    assert first.returncode == 0, err
    assert json.loads(stdout.strip().splitlines()[-1])["controller"] == "constant:2.5,3.0"
    rows = np.loadtxt(out, delimiter=",", skiprows=1)
    np.testing.assert_allclose(rows[:, 51:53], [[2.5, 3.0]] * len(rows))  # the first's output
    assert not os.path.exists(f"{out}.lock")


# ----------------------------------------------------------------------------------------------
# Items 1 and 3: a policy is one unit, verified on load.

# A process that saves a policy and is killed (SIGKILL) just after the atomic write of the
# file named by argv[2] ("eqx" or "json").
_KILLED_SAVE = """
    import os, signal, sys
    import jax
    from distil_jax import Column, policy_io
    from distil_jax.policy import MLPPolicy

    real = policy_io.atomic_write

    def write_then_die(path, data, **kw):
        real(path, data, **kw)
        if str(path).endswith(sys.argv[2]):
            os.kill(os.getpid(), signal.SIGKILL)

    policy_io.atomic_write = write_then_die
    column = Column()
    policy = MLPPolicy(column, jax.random.PRNGKey(int(sys.argv[3])), names=["T5", "T10"], width=4)
    policy_io.save_policy(sys.argv[1], policy, force=True)
"""


def test_a_save_killed_between_the_files_is_unfinished_and_redone(
    tmp_path, seq_csv, capsys, column
):
    path = tmp_path / "p"
    proc = python_process(_KILLED_SAVE, path, "eqx", 1)
    proc.communicate(timeout=300)
    assert proc.returncode == -signal.SIGKILL
    assert policy_status(path) == "unfinished"
    rc = main(_simulate_argv(seq_csv, tmp_path / "o.csv", str(path)))
    _one_line_error(rc, capsys.readouterr().err, "is an unfinished save")
    # The next save (no force needed) makes it whole.
    again = MLPPolicy(column, jax.random.PRNGKey(1), names=["T5", "T10"], width=4)
    save_policy(path, again)
    assert policy_status(path) == "saved"
    assert main(_simulate_argv(seq_csv, tmp_path / "o.csv", str(path))) == 0


def test_an_overwrite_killed_between_the_files_never_mixes_two_policies(tmp_path, column):
    path = tmp_path / "p"
    old = MLPPolicy(column, jax.random.PRNGKey(0), names=["T5", "T10"], width=4)
    save_policy(path, old)
    proc = python_process(_KILLED_SAVE, path, "eqx", 2)  # force=True over the old policy
    proc.communicate(timeout=300)
    assert proc.returncode == -signal.SIGKILL
    assert policy_status(path) == "unfinished"  # not the new leaves under the old metadata
    proc = python_process(_KILLED_SAVE, path, "json", 2)  # killed after the commit marker: whole
    proc.communicate(timeout=300)
    assert proc.returncode == -signal.SIGKILL
    assert policy_status(path) == "saved"
    new = MLPPolicy(column, jax.random.PRNGKey(2), names=["T5", "T10"], width=4)
    loaded, _ = load_policy(path)
    assert np.array_equal(loaded.W1, new.W1)


def test_simulate_refuses_a_tampered_policy(tmp_path, seq_csv, capsys, column, policy):
    _, meta_path = save_policy(tmp_path / "sel", policy, column=column)
    text = open(meta_path).read()
    assert '"T10"' in text
    open(meta_path, "w").write(text.replace('"T10"', '"T11"'))
    rc = main(_simulate_argv(seq_csv, tmp_path / "o.csv", str(tmp_path / "sel")))
    _one_line_error(rc, capsys.readouterr().err, "was changed or corrupted after it was saved")
    assert not (tmp_path / "o.csv").exists()
    open(meta_path, "w").write(text)
    leaves = tmp_path / "sel.eqx"
    data = bytearray(leaves.read_bytes())
    data[len(data) // 3] ^= 0x04  # one bit of one parameter
    leaves.write_bytes(bytes(data))
    rc = main(_simulate_argv(seq_csv, tmp_path / "o.csv", str(tmp_path / "sel")))
    _one_line_error(rc, capsys.readouterr().err, "is truncated or corrupt")


def test_save_policy_into_a_directory_path_is_refused(tmp_path, column, policy):
    with pytest.raises(UserInputError, match="must name a file"):
        save_policy(str(tmp_path) + os.sep, policy, column=column)
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------------------------
# Item 7: a file cannot ask for more than the bounds (checked before anything is allocated).


@pytest.mark.parametrize("t_last", ["1e9", "1e300"])
def test_a_sequence_past_the_time_bound_is_one_line(tmp_path, capsys, no_simulation, t_last):
    from distil_jax.disturbances import MAX_T_END

    seq = tmp_path / "long.csv"
    seq.write_text(f"t,F,zF,qF\n0,1,0.5,1\n{t_last},1,0.5,1\n")
    rc = main(_simulate_argv(seq, tmp_path / "o.csv"))
    _one_line_error(rc, capsys.readouterr().err, f"line 3: t = {float(t_last)!r} min is past")
    assert MAX_T_END == 100_000.0  # docs/cli.md
    assert not (tmp_path / "o.csv").exists()


def test_a_sequence_past_the_row_or_byte_bound_is_refused_unread(tmp_path, monkeypatch):
    from pathlib import Path

    from distil_jax import disturbances
    from distil_jax.disturbances import read_disturbances

    rows = tmp_path / "rows.csv"
    rows.write_text("t,F,zF,qF\n" + "".join(f"{k},1,0.5,1\n" for k in range(5)))
    monkeypatch.setattr(disturbances, "MAX_ROWS", 4)
    with pytest.raises(UserInputError, match=r"rows.csv: line 6: more than the 4 rows"):
        read_disturbances(rows)
    big = tmp_path / "big.csv"
    with open(big, "wb") as f:
        f.truncate(disturbances.MAX_CSV_BYTES + 1)  # sparse: no disk used
    monkeypatch.setattr(Path, "read_text", lambda *a, **k: pytest.fail("read before the check"))
    with pytest.raises(UserInputError, match=r"has 134,217,729 bytes, more than the 134,217,728"):
        read_disturbances(big)


def test_a_csv_field_over_the_parser_limit_is_one_line(tmp_path):
    from distil_jax.disturbances import read_disturbances

    seq = tmp_path / "field.csv"
    seq.write_text('t,F,zF,qF\n0,1,0.5,"' + "1" * 200_000 + '"\n')
    with pytest.raises(UserInputError, match=r"field.csv: line 2: not a valid CSV row \(field la"):
        read_disturbances(seq)
