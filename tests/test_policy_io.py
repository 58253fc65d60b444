"""Saving and loading policies: round trip, metadata, refusal to overwrite, every bad file."""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from distil_jax import Column
from distil_jax.errors import UserInputError
from distil_jax.policy import MLPPolicy
from distil_jax.policy_io import (
    FORMAT_VERSION,
    _metadata_digest,
    load_policy,
    policy_paths,
    policy_status,
    save_policy,
)


@pytest.fixture
def policy(column):
    p = MLPPolicy(column, jax.random.PRNGKey(8), names=["T5", "T10", "T16", "T21"], width=150)
    # Trained-looking values, so that a load from a fresh template cannot pass by accident.
    return eqx.tree_at(lambda q: q.H, p, jnp.array([0.5, -1.25, 2.0, 0.003]))


def _save(tmp_path, policy, column, **kw):
    return save_policy(
        tmp_path / "sel",
        policy,
        column=column,
        training_config={"preset": "sel", "width": 150},
        seed=5,
        loss_history=np.array([3.0, 2.0, np.nan, 1.0]),
        loss_summary={"final": 1.0},
        **kw,
    )


def _write_sealed(meta_path, meta):
    """Write ``meta`` with a valid checksum: a file crafted to pass it, to reach the checks
    behind it."""
    meta = dict(meta, metadata_sha256=_metadata_digest(meta))
    open(meta_path, "w").write(json.dumps(meta))


def _equal(a, b):
    la = jax.tree_util.tree_leaves(eqx.filter(a, eqx.is_array))
    lb = jax.tree_util.tree_leaves(eqx.filter(b, eqx.is_array))
    return all(np.array_equal(x, y) for x, y in zip(la, lb, strict=True))


def test_round_trip_and_metadata(tmp_path, column, policy):
    leaves, meta_path = _save(tmp_path, policy, column)
    assert (leaves, meta_path) == policy_paths(tmp_path / "sel.eqx")
    loaded, meta = load_policy(tmp_path / "sel")
    assert _equal(loaded, policy) and loaded.measurement_names == policy.measurement_names
    y = column.measurements(column.equimolar_state(), column.d_nominal)
    np.testing.assert_array_equal(loaded(y), policy(y))
    assert meta["format_version"] == FORMAT_VERSION
    assert meta["measurement_names"] == ["T5", "T10", "T16", "T21"] and meta["width"] == 150
    assert meta["seed"] == 5 and meta["training_config"]["preset"] == "sel"
    assert meta["loss_summary"] == {"final": 1.0}
    assert meta["loss_history"] == [3.0, 2.0, None, 1.0]
    assert "package_version" in meta
    # Loading by the .eqx path works too.
    assert _equal(load_policy(leaves)[0], policy)


def test_never_overwrites_without_force(tmp_path, column, policy):
    _save(tmp_path, policy, column)
    other = eqx.tree_at(lambda q: q.b1, policy, jnp.array([1.0, 2.0]))
    with pytest.raises(FileExistsError, match="refusing to overwrite the existing policy"):
        _save(tmp_path, other, column)
    assert _equal(load_policy(tmp_path / "sel")[0], policy)
    _save(tmp_path, other, column, force=True)
    assert _equal(load_policy(tmp_path / "sel")[0], other)


def test_wrong_version(tmp_path, column, policy):
    _, meta_path = _save(tmp_path, policy, column)
    meta = json.loads(open(meta_path).read())
    meta["format_version"] = 99
    open(meta_path, "w").write(json.dumps(meta))
    with pytest.raises(UserInputError, match="format version 99"):
        load_policy(tmp_path / "sel")


def test_truncated_and_corrupt_leaves(tmp_path, column, policy):
    leaves, _ = _save(tmp_path, policy, column)
    data = open(leaves, "rb").read()
    open(leaves, "wb").write(data[: len(data) // 2])
    with pytest.raises(UserInputError, match="truncated or corrupt"):
        load_policy(tmp_path / "sel")
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF
    open(leaves, "wb").write(bytes(flipped))
    with pytest.raises(UserInputError, match="truncated or corrupt"):
        load_policy(tmp_path / "sel")


def test_corrupt_or_missing_metadata(tmp_path, column, policy):
    leaves, meta_path = _save(tmp_path, policy, column)
    open(meta_path, "w").write("{not json")
    with pytest.raises(UserInputError, match="metadata .* is corrupt"):
        load_policy(tmp_path / "sel")
    open(meta_path, "w").write(json.dumps({"hello": 1}))
    with pytest.raises(UserInputError, match="not distil_jax policy metadata"):
        load_policy(tmp_path / "sel")
    import os

    os.unlink(meta_path)
    with pytest.raises(UserInputError, match="unfinished save .* save the policy again"):
        load_policy(tmp_path / "sel")
    assert policy_status(tmp_path / "sel") == "unfinished"
    os.unlink(leaves)
    with pytest.raises(UserInputError, match="no saved policy"):
        load_policy(tmp_path / "sel")


def test_mismatched_architecture(tmp_path, column, policy):
    _, meta_path = _save(tmp_path, policy, column)
    meta = json.loads(open(meta_path).read())
    for field, value, match in (
        ("width", 149, "does not match its metadata"),
        ("measurement_names", ["T5", "T10", "T16"], "does not match its metadata"),
        ("measurement_names", ["T5", "T10", "T16", "T99"], "does not fit this column"),
        ("policy_class", "Transformer", "unknown policy class"),
    ):
        bad = dict(meta, **{field: value})
        open(meta_path, "w").write(json.dumps(bad))
        with pytest.raises(UserInputError, match="changed or corrupted after it was saved"):
            load_policy(tmp_path / "sel")
        _write_sealed(meta_path, bad)
        with pytest.raises(UserInputError, match=match):
            load_policy(tmp_path / "sel")
    open(meta_path, "w").write(json.dumps(meta))
    col_a = Column(n_stages=41, feed_stage=21, alpha=1.5)
    with pytest.raises(UserInputError, match="mismatched architecture"):
        load_policy(tmp_path / "sel", col_a)
    del meta["width"]
    _write_sealed(meta_path, meta)
    with pytest.raises(UserInputError, match="incomplete"):
        load_policy(tmp_path / "sel")


def test_the_metadata_carries_its_own_checksum_and_a_changed_name_is_refused(
    tmp_path, column, policy
):
    _, meta_path = _save(tmp_path, policy, column)
    meta = json.loads(open(meta_path).read())
    assert meta["metadata_sha256"] == _metadata_digest(meta)
    assert policy_status(tmp_path / "sel") == "saved"
    text = open(meta_path).read()
    open(meta_path, "w").write(text.replace('"T10"', '"T11"'))  # a hand edit of one name
    with pytest.raises(UserInputError, match=r"^policy metadata .*sel.json was changed or corr"):
        load_policy(tmp_path / "sel")
    assert policy_status(tmp_path / "sel") == "damaged"
    meta["seed"] = 6  # any field counts, not only the architecture
    open(meta_path, "w").write(json.dumps(meta))
    with pytest.raises(UserInputError, match="checksum differs"):
        load_policy(tmp_path / "sel")
    open(meta_path, "w").write(text)  # the original, reformatted or not, loads
    assert _equal(load_policy(tmp_path / "sel")[0], policy)
    open(meta_path, "w").write(json.dumps(json.loads(text), indent=4, sort_keys=True))
    assert _equal(load_policy(tmp_path / "sel")[0], policy)


def test_every_single_bit_flip_of_the_leaves_is_refused(tmp_path, column, policy):
    leaves, _ = _save(tmp_path, policy, column)
    data = open(leaves, "rb").read()
    for i in np.random.default_rng(0).choice(8 * len(data), 40, replace=False):
        flipped = bytearray(data)
        flipped[i // 8] ^= 1 << (i % 8)
        open(leaves, "wb").write(bytes(flipped))
        with pytest.raises(UserInputError, match="truncated or corrupt"):
            load_policy(tmp_path / "sel")
        assert policy_status(tmp_path / "sel") == "damaged"


def test_an_unfinished_save_is_never_loaded_and_is_replaced_by_the_next(tmp_path, column, policy):
    assert policy_status(tmp_path / "sel") == "absent"
    leaves, meta_path = _save(tmp_path, policy, column)
    import os

    os.unlink(meta_path)  # the state a crash between the two files leaves
    assert policy_status(tmp_path / "sel") == "unfinished"
    with pytest.raises(UserInputError, match="unfinished save"):
        load_policy(tmp_path / "sel")
    other = eqx.tree_at(lambda q: q.b1, policy, jnp.array([1.0, 2.0]))
    _save(tmp_path, other, column)  # no force needed: nothing finished is replaced
    assert policy_status(tmp_path / "sel") == "saved"
    assert _equal(load_policy(tmp_path / "sel")[0], other)


def test_an_overwrite_removes_the_old_metadata_before_the_new_leaves(
    tmp_path, column, policy, monkeypatch
):
    from distil_jax import policy_io

    _save(tmp_path, policy, column)
    calls = []

    def crash(path, data, **kw):  # the process dies while writing the new leaves
        calls.append(path)
        raise KeyboardInterrupt

    monkeypatch.setattr(policy_io, "atomic_write", crash)
    other = eqx.tree_at(lambda q: q.b1, policy, jnp.array([1.0, 2.0]))
    with pytest.raises(KeyboardInterrupt):
        _save(tmp_path, other, column, force=True)
    assert [str(c).endswith(".eqx") for c in calls] == [True]
    # Never the new metadata beside the old leaves or the reverse: an unfinished save.
    assert policy_status(tmp_path / "sel") == "unfinished"


@pytest.mark.parametrize("target", ["adir/", "adir", "adir/.", "adir.eqx"])
def test_a_policy_path_naming_a_directory_is_refused(tmp_path, column, policy, target):
    (tmp_path / "adir").mkdir()
    (tmp_path / "adir.eqx").mkdir()
    with pytest.raises(UserInputError, match="must name a file"):
        save_policy(str(tmp_path / target), policy, column=column)
    assert list((tmp_path / "adir").iterdir()) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adir", "adir.eqx"]


def test_only_mlp_policies_are_saved(tmp_path):
    with pytest.raises(TypeError, match="MLPPolicy"):
        save_policy(tmp_path / "x", object())


def test_save_refuses_a_column_the_policy_was_not_built_for(tmp_path):
    col_a = Column(n_stages=41, feed_stage=21, alpha=1.5, LT_nominal=2.70629, VB_nominal=3.20629)
    p = MLPPolicy(col_a, jax.random.PRNGKey(1))
    with pytest.raises(ValueError, match=r"46 candidate measurements.*by default the paper's"):
        save_policy(tmp_path / "a", p)  # no column=: the paper's column has 30 candidates
    assert list(tmp_path.iterdir()) == []
    save_policy(tmp_path / "a", p, column=col_a)
    loaded, meta = load_policy(tmp_path / "a", col_a)
    assert _equal(loaded, p) and meta["column"] == {"n_stages": 41, "feed_stage": 21}


def test_a_policy_with_a_zero_output_bias_loads_for_any_column(tmp_path):
    # A column whose nominal inputs lie below u_max / 2: only output_bias="zero" builds there,
    # and loading must not need the nominal bias (the saved leaves replace the template's).
    col = Column(LT_nominal=1.2, VB_nominal=1.5)
    p = MLPPolicy(col, jax.random.PRNGKey(2), output_bias="zero")
    p = eqx.tree_at(lambda q: q.b1, p, jnp.array([0.3, -0.7]))
    save_policy(tmp_path / "low", p, column=col)
    loaded, _ = load_policy(tmp_path / "low", col)
    assert _equal(loaded, p)


# The first committed study's κ_sel, a file of the first policy format (tests/data/policy_format1),
# and its objectives before the plant interface and stateful policies were added (computed then:
# batch_objective over 5 min from the steady and the equimolar state, nominal d and
# d·(1.05, 0.95, 0.9), no noise; and simulate over the test sequence's first 60 min, its
# cumulative objective). Recorded on another machine: a CPU with other vector widths rounds
# differently, and the adaptive solve (rtol 1e-6) can then accept other steps (measured on an
# AVX-512 host: 1.7e-8 relative), so the objectives are compared to the solver's rtol; a wrong
# weight, bias or output box would change them by orders of magnitude more.
RECORDED_RTOL = 1e-6
PAPER_OBJECTIVES = {
    "sel": (1.0151358687292595e-05, 0.32097284474282184, 0.0008504542878433302),
}


@pytest.mark.parametrize("name", sorted(PAPER_OBJECTIVES))
def test_a_first_format_policy_loads_and_gives_its_objectives(column, name):
    import pathlib

    from distil_jax.closed_loop import batch_objective, sample_times, simulate
    from distil_jax.disturbances import read_disturbances

    here = pathlib.Path(__file__).resolve().parent
    policy, meta = load_policy(here / "data" / "policy_format1" / name)
    # Files of the first format: u_max only, no output box, candidate names or plant record.
    assert meta["policy_class"] == "MLPPolicy" and "output_bounds" not in meta
    assert (policy.u_low, policy.u_high) == ((1.375, 1.625), (2.75, 3.25))
    z0s = jnp.stack([column.steady_state(), column.equimolar_state()])
    ds = jnp.stack([column.d_nominal, column.d_nominal * jnp.array([1.05, 0.95, 0.9])])
    J, ok = batch_objective(column, policy, z0s, jnp.zeros((2, 30)), ds, 5.0)
    assert np.all(ok)
    np.testing.assert_allclose(J, PAPER_OBJECTIVES[name][:2], rtol=RECORDED_RTOL)
    if name == "sel":  # one long run as well
        seq = read_disturbances(here.parent / "results" / "paper" / "sequences" / "test.csv")
        ts = jnp.asarray(sample_times(0.0, 60.0, 0.5))
        sol = simulate(column, policy, column.equimolar_state(), seq, ts)
        np.testing.assert_allclose(
            sol.cumulative_objective, PAPER_OBJECTIVES[name][2], rtol=RECORDED_RTOL
        )
