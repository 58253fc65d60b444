"""Checkpoints carry a SHA-256 of their header and payload: a changed file is refused."""

import json
import random

import jax
import pytest

from distil_jax import training as tr
from distil_jax.errors import UserInputError
from distil_jax.training import checkpoint

CHANGED = "was changed or corrupted after it was written"


@pytest.fixture(scope="module")
def run(column):
    """A run's config, seed, initial policy and the bytes of a checkpoint at iteration 2."""
    config = tr.preset("all", horizon=0.5, schedule=((4, 2),), learning_rate=1e-2)
    init = tr.initial_policy(column, config, 1)
    return config, 1, init


def _save(path, run, iteration=2):
    config, seed, init = run
    state = tr.TrainState.initial(init, tr.make_optimizer(config))
    history = {"loss": [1.0] * iteration, "skipped": [False] * iteration, "phase": [0] * iteration}
    checkpoint.save(str(path), config, seed, (0, iteration), history, state)


def _load(path, run, column):
    config, seed, init = run
    return checkpoint.load(str(path), config, seed, column, init)


def _split(raw: bytes) -> tuple[int, int]:
    """(start, end) of the header in a checkpoint's bytes."""
    off = len(checkpoint.CHECKPOINT_MAGIC)
    n = int.from_bytes(raw[off : off + 8], "little")
    return off + 8, off + 8 + n


def test_a_checkpoint_round_trips_with_its_checksum(tmp_path, run, column):
    _save(tmp_path / "c.ckpt", run)
    raw = (tmp_path / "c.ckpt").read_bytes()
    start, end = _split(raw)
    header = json.loads(raw[start:end])
    assert header["format"] == 3 and len(header["sha256"]) == 64
    assert "sha256" not in checkpoint.read(str(tmp_path / "c.ckpt"))[0]
    saved = _load(tmp_path / "c.ckpt", run, column)
    assert saved.iteration == 2 and saved.history["loss"] == [1.0, 1.0]


def test_single_bit_flips_are_refused(tmp_path, run, column):
    _save(tmp_path / "c.ckpt", run)
    raw = (tmp_path / "c.ckpt").read_bytes()
    _, end = _split(raw)
    rng = random.Random(0)
    bad = tmp_path / "bad.ckpt"
    # 20 flips in the payload: all refused as changed.
    for _ in range(20):
        bit = rng.randrange(end * 8, len(raw) * 8)
        flipped = bytearray(raw)
        flipped[bit // 8] ^= 1 << (bit % 8)
        bad.write_bytes(bytes(flipped))
        with pytest.raises(UserInputError, match=CHANGED):
            _load(bad, run, column)
    # 20 flips anywhere (magic, length, header, payload): all refused.
    for _ in range(20):
        bit = rng.randrange(len(raw) * 8)
        flipped = bytearray(raw)
        flipped[bit // 8] ^= 1 << (bit % 8)
        bad.write_bytes(bytes(flipped))
        with pytest.raises(UserInputError):
            _load(bad, run, column)


def test_an_edited_header_is_refused(tmp_path, run, column):
    _save(tmp_path / "c.ckpt", run)
    raw = (tmp_path / "c.ckpt").read_bytes()
    start, end = _split(raw)
    head = raw[start:end]
    assert b'"iteration": 2,' in head
    edited = raw[:start] + head.replace(b'"iteration": 2,', b'"iteration": 4,') + raw[end:]
    (tmp_path / "c.ckpt").write_bytes(edited)
    with pytest.raises(UserInputError, match=CHANGED + r".*delete it and train afresh"):
        _load(tmp_path / "c.ckpt", run, column)
    with pytest.raises(UserInputError, match=CHANGED):
        tr.checkpoint_progress(tmp_path / "c.ckpt")
    # Removing the checksum of a format-3 file does not pass it off as an old one.
    header = json.loads(raw[start:end])
    del header["sha256"]
    head = json.dumps(header).encode()
    magic = checkpoint.CHECKPOINT_MAGIC
    (tmp_path / "c.ckpt").write_bytes(magic + len(head).to_bytes(8, "little") + head + raw[end:])
    with pytest.raises(UserInputError, match=CHANGED):
        _load(tmp_path / "c.ckpt", run, column)


def test_a_checkpoint_without_a_checksum_still_resumes(tmp_path, column):
    """A format-2 file (written before checkpoints had a checksum) resumes bit-identically."""
    config = tr.preset("all", horizon=0.5, schedule=((4, 2),), learning_rate=1e-2)
    states = tr.open_loop_states(column, jax.random.PRNGKey(11), 8)
    ckpt = tmp_path / "old.ckpt"

    def stop(phase, i, loss):
        if (phase, i) == (0, 2):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        tr.train(
            column, config, states, seed=1, progress=False, checkpoint_path=ckpt,
            checkpoint_every=2, callback=stop,
        )  # fmt: skip
    header, payload = checkpoint.read(str(ckpt))  # the checksum removed
    header["format"] = 2
    head = json.dumps(header).encode()
    ckpt.write_bytes(tr.CHECKPOINT_MAGIC + len(head).to_bytes(8, "little") + head + payload)
    assert tr.checkpoint_progress(ckpt) == (2, 4)
    resumed = tr.train(
        column, config, states, seed=1, progress=False, checkpoint_path=ckpt, resume=True
    )
    full = tr.train(column, config, states, seed=1, progress=False)
    assert all(
        (a == b).all()
        for a, b in zip(jax.tree.leaves(resumed.policy), jax.tree.leaves(full.policy), strict=True)
    )
    assert list(resumed.history["loss"]) == list(full.history["loss"])
