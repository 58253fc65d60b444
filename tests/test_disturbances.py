"""Disturbance sequences: the multi-level generator, the CSV format, the plot."""

import numpy as np
import pytest

from distil_jax.column import Column
from distil_jax.disturbances import (
    DisturbanceSequence,
    SequenceSettings,
    amplitude_levels,
    disturbances_to_csv,
    generate_sequence,
    plot_disturbances,
    read_disturbances,
    write_disturbances,
)
from distil_jax.errors import UserInputError

COL = Column()


def _check_structure(seq, s: SequenceSettings, levels: np.ndarray, d_start: np.ndarray):
    t = np.asarray(seq.times)
    v = np.asarray(seq.values)
    assert t.shape == (s.n_changes + 2,)
    assert t[0] == 0.0 and t[1] == s.t_start
    np.testing.assert_array_equal(v[0], d_start)
    np.testing.assert_array_equal(v[-1], v[-2])  # the end row repeats the last change
    dwell = s.dwell_levels()
    for k in range(1, s.n_changes + 1):
        # Each dwell is exactly one configured level (times are built as t + level).
        assert np.any(t[k] + dwell == t[k + 1]), f"dwell after change {k} is not a level"
        changed = np.flatnonzero(v[k] != v[k - 1])
        assert changed.size == 1, f"change {k} altered {changed.size} disturbances"
        j = changed[0]
        assert v[k, j] in levels[j], f"change {k}: {v[k, j]} is not a level of column {j}"
    return t, v


def test_generator_defaults_levels_dwell_and_ranges():
    col = Column()
    s = SequenceSettings()
    seq = generate_sequence(7, col, s)
    levels = amplitude_levels(15, col)
    np.testing.assert_array_equal(levels[0], np.linspace(0.8, 1.2, 15))
    np.testing.assert_array_equal(levels[1], np.linspace(0.4, 0.6, 15))
    np.testing.assert_array_equal(levels[2], np.linspace(0.8, 1.0, 15))
    np.testing.assert_array_equal(s.dwell_levels(), np.linspace(0.5, 10.0, 10))
    t, v = _check_structure(seq, s, levels, np.asarray(col.d_nominal))
    lo, hi = np.asarray(col.d_min), np.asarray(col.d_max)
    assert np.all(v >= lo) and np.all(v <= hi)
    # 100 draws over 3 disturbances and 10 dwell levels: all of them occur.
    changed = [int(np.flatnonzero(v[k] != v[k - 1])[0]) for k in range(1, 101)]
    assert set(changed) == {0, 1, 2}
    assert len(np.unique(np.round(np.diff(t[1:]), 9))) == 10
    # Before the first change (t < 15) the column sees the nominal disturbances.
    np.testing.assert_array_equal(np.asarray(seq(14.999)), np.asarray(col.d_nominal))
    assert not np.array_equal(np.asarray(seq(15.0)), np.asarray(col.d_nominal))


def test_generator_custom_settings_and_ranges():
    s = SequenceSettings(
        n_changes=40,
        dwell_min=1.0,
        dwell_max=4.0,
        n_dwell_levels=4,
        n_amplitude_levels=5,
        t_start=5.0,
    )
    d_min, d_max, d0 = (
        np.array([0.5, 0.3, 0.6]),
        np.array([1.5, 0.7, 0.9]),
        np.array([1.0, 0.5, 0.75]),
    )
    seq = generate_sequence(3, settings=s, d_min=d_min, d_max=d_max, d_start=d0)
    levels = amplitude_levels(5, d_min=d_min, d_max=d_max)
    np.testing.assert_array_equal(levels[2], np.linspace(0.6, 0.9, 5))
    _, v = _check_structure(seq, s, levels, d0)
    assert np.all(v[1:] >= d_min) and np.all(v[1:] <= d_max)
    assert np.unique(np.round(np.diff(np.asarray(seq.times)[1:]), 9)).size == 4


def test_generator_without_forced_change_may_repeat_a_level():
    s = SequenceSettings(n_changes=200, n_amplitude_levels=2, force_change=False)
    v = np.asarray(generate_sequence(0, COL, settings=s).values)
    assert np.any(np.all(v[1:-1] == v[:-2], axis=1))  # some "changes" change nothing
    s_forced = SequenceSettings(n_changes=200, n_amplitude_levels=2)
    v = np.asarray(generate_sequence(0, COL, settings=s_forced).values)
    assert not np.any(np.all(v[1:-1] == v[:-2], axis=1))


def test_same_seed_same_file_and_exact_round_trip(tmp_path):
    a, b, c = tmp_path / "a.csv", tmp_path / "b.csv", tmp_path / "c.csv"
    write_disturbances(a, generate_sequence(11, COL))
    write_disturbances(b, generate_sequence(11, COL))
    write_disturbances(c, generate_sequence(12, COL))
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()
    seq = generate_sequence(11, COL)
    back = read_disturbances(a)
    np.testing.assert_array_equal(np.asarray(back.times), np.asarray(seq.times))
    np.testing.assert_array_equal(np.asarray(back.values), np.asarray(seq.values))
    lines = a.read_text().splitlines()
    assert lines[0] == "t,F,zF,qF" and lines[1].startswith("0.0,")
    assert len(lines) == 1 + 102
    # Non-grid values (e.g. 0.1 + 0.2) survive the text round trip bit for bit.
    row = [0.1 + 0.7, 1 / 3, 0.9]
    odd = DisturbanceSequence([0.0, 0.1 + 0.2, 7.3], [[1.0, 0.5, 1.0], row, row])
    write_disturbances(c, odd)
    back = read_disturbances(c)
    np.testing.assert_array_equal(np.asarray(back.times), np.asarray(odd.times))
    np.testing.assert_array_equal(np.asarray(back.values), np.asarray(odd.values))
    assert disturbances_to_csv(back) == c.read_text()


def test_write_refuses_to_overwrite_without_force(tmp_path):
    p = tmp_path / "s.csv"
    write_disturbances(p, generate_sequence(1, COL))
    with pytest.raises(FileExistsError, match="exists"):
        write_disturbances(p, generate_sequence(2, COL), force=False)


GOOD = ["t,F,zF,qF", "0.0,1.0,0.5,1.0", "15.0,1.1,0.5,1.0", "20.0,1.1,0.5,1.0"]


def _with(lines):
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", r"line 1: empty file"),
        (_with(["time,F,zF,qF", *GOOD[1:]]), r"line 1: header must be t,F,zF,qF"),
        (_with([*GOOD[:2], "15.0,1.1,0.5", GOOD[3]]), r"line 3: expected 4"),
        (_with([*GOOD[:2], "15.0,abc,0.5,1.0", GOOD[3]]), r"line 3: values must be numbers"),
        (_with([*GOOD[:2], "15.0,nan,0.5,1.0", GOOD[3]]), r"line 3: values must be finite"),
        (_with([GOOD[0], "1.0,1.0,0.5,1.0", *GOOD[2:]]), r"line 2: the first row must be at t = 0"),
        (_with([*GOOD[:3], "15.0,1.1,0.5,1.0"]), r"line 4: times must strictly increase"),
        (_with([*GOOD[:3], "10.0,1.1,0.5,1.0"]), r"line 4: times must strictly increase"),
        (_with([*GOOD[:2], "15.0,-0.1,0.5,1.0", GOOD[3]]), r"line 3: F = -0.1 is outside"),
        (_with([*GOOD[:2], "15.0,1.0,1.5,1.0", GOOD[3]]), r"line 3: zF = 1.5 is outside"),
        (_with([*GOOD[:2], "15.0,1.0,0.5,-0.2", GOOD[3]]), r"line 3: qF = -0.2 is outside"),
        (_with([*GOOD[:3], "20.0,1.2,0.5,1.0"]), r"line 4: the last row marks the end"),
        (_with(GOOD[:2]), r"line 2: need at least two rows"),
        (_with(GOOD[:1]), r"line 2: need at least two rows"),
    ],
)
def test_malformed_csv_names_the_line(tmp_path, text, match):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(UserInputError, match=match) as info:
        read_disturbances(p)
    assert str(p) in str(info.value)


def test_read_accepts_good_file_and_optional_ranges(tmp_path):
    p = tmp_path / "good.csv"
    p.write_text(_with(GOOD) + "\n\n")  # trailing blank lines are ignored
    seq = read_disturbances(p)
    np.testing.assert_array_equal(np.asarray(seq.times), [0.0, 15.0, 20.0])
    with pytest.raises(UserInputError, match=r"line 3: F = 1.1 is outside the range \[0.8, 1.05\]"):
        read_disturbances(p, d_min=[0.8, 0.4, 0.8], d_max=[1.05, 0.6, 1.0])
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_disturbances(tmp_path / "missing.csv")


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_changes": 0}, "n_changes must be an integer >= 1"),
        ({"n_changes": 2.5}, "n_changes must be an integer >= 1"),
        ({"dwell_min": 0.0}, "0 < dwell_min <= dwell_max"),
        ({"dwell_min": 5.0, "dwell_max": 1.0}, "0 < dwell_min <= dwell_max"),
        ({"n_dwell_levels": 0}, "n_dwell_levels must be an integer >= 1"),
        ({"n_amplitude_levels": 1}, "n_amplitude_levels must be an integer >= 2"),
        ({"t_start": -1.0}, "t_start must be a finite number >= 0"),
    ],
)
def test_bad_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SequenceSettings(**kwargs)


def test_bad_generator_inputs():
    with pytest.raises(ValueError, match="seed must be a non-negative integer"):
        generate_sequence(-1, COL)
    with pytest.raises(ValueError, match="d_min < d_max"):
        generate_sequence(0, d_min=[1.0, 0.4, 0.8], d_max=[0.9, 0.6, 1.0])


def test_t_start_zero_puts_the_first_change_at_t0():
    s = SequenceSettings(n_changes=5, t_start=0.0)
    seq = generate_sequence(4, COL, settings=s)
    t, v = np.asarray(seq.times), np.asarray(seq.values)
    assert t.shape == (6,) and t[0] == 0.0
    assert not np.array_equal(v[0], np.asarray(Column().d_nominal))


def test_plot_writes_png(tmp_path):
    p = tmp_path / "fig" / "dist.png"
    fig = plot_disturbances(generate_sequence(1, COL, settings=SequenceSettings(n_changes=8)), p)
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(fig.axes) == 3


def test_reader_accepts_a_bom_and_names_unreadable_files(tmp_path):
    from distil_jax.disturbances import read_disturbances

    p = tmp_path / "bom.csv"
    p.write_bytes("\ufefft,F,zF,qF\n0,1,0.5,1\n5,1,0.5,1\n".encode())
    assert float(read_disturbances(p).t_end) == 5.0
    p.write_bytes("t,F,zF,qF\n0,1,0.5,1\n".encode("utf-16"))
    with pytest.raises(ValueError, match=r"bom.csv is not UTF-8 text"):
        read_disturbances(p)
    with pytest.raises(ValueError, match="is a directory"):
        read_disturbances(tmp_path)


def test_generator_needs_a_plant_or_ranges():
    with pytest.raises(ValueError, match="give a plant"):
        generate_sequence(0)
    with pytest.raises(ValueError, match="give a plant .* or d_start"):
        generate_sequence(0, d_min=[0.8, 0.4, 0.8], d_max=[1.2, 0.6, 1.0])


def test_sequence_of_another_plant_size_and_its_csv(tmp_path):
    seq = generate_sequence(5, d_min=[0.0, 10.0], d_max=[1.0, 20.0], d_start=[0.5, 15.0])
    assert np.asarray(seq.values).shape[1] == 2
    path = write_disturbances(tmp_path / "two.csv", seq, names=("a", "b"))
    assert path.read_text().splitlines()[0] == "t,a,b"
    back = read_disturbances(path, names=("a", "b"))
    np.testing.assert_array_equal(np.asarray(back.values), np.asarray(seq.values))
    with pytest.raises(UserInputError, match="header must be t,F,zF,qF"):
        read_disturbances(path)
