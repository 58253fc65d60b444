"""``distil-jax train``: train and save a policy (docs/cli.md; presets docs/training.md).

``--region FILE`` is the operating-region ``.npz``: a file written by
:func:`distil_jax.region.save_region` is read with :func:`distil_jax.region.load_region` (its
``initial_states`` and ``noise``); any other ``.npz`` must hold an array ``initial_states``
(N, 2n) and may hold ``noise`` (N_η, m). Without
``--region`` the initial states are 200 states of short open-loop runs around the steady state
(:func:`distil_jax.training.open_loop_states`) — a stand-in, announced on stderr.

``--preset reg`` (or any ``--l1 > 0``) is the κ_reg procedure: a run with the elastic net, then
a retrain on the measurements it kept, for ``--retrain-iterations`` (one stage at the last
minibatch size; default: the penalised run's schedule again). The study (``distil-jax
reproduce``) retrains for its full schedule (docs/training.md, Training).

The policy is saved as ``OUT.eqx`` + ``OUT.json`` (:mod:`distil_jax.policy_io`); the checkpoint
is ``OUT.ckpt`` (every ``--checkpoint-every`` iterations, atomic); ``--resume`` continues from
it. An existing policy, or the checkpoint of an unfinished run (without ``--resume``), is never
overwritten without ``--force`` (checked before training). The last stdout line is a JSON
summary.

``--processes N`` (N > 1) checks the arguments, then starts N workers of the same command that
split every minibatch between them (:mod:`distil_jax.parallel`; each minibatch size must be a
multiple of N); worker 0 shows progress, writes the checkpoint and the policy (its metadata
records ``processes``) and prints the summary.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys

from ..errors import check_seed

__all__ = ["register", "run", "load_region_file"]


def register(sub) -> None:
    p = sub.add_parser(
        "train",
        help="train an output-feedback policy (presets all, all_nonoise, reg, sel)",
        description="Optimise-and-learn training of a policy through the closed loop.",
    )
    p.add_argument(
        "--preset", required=True, help="all | all_nonoise | reg | sel (docs/training.md)"
    )
    p.add_argument("--out", required=True, metavar="PATH", help="policy path (PATH.eqx/.json)")
    p.add_argument("--region", default=None, metavar="FILE", help="operating-region .npz")
    p.add_argument("--iterations", type=int, default=None, help="one stage of N iterations")
    p.add_argument("--batch", type=int, default=None, help="minibatch size n_s")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--horizon", type=float, default=None, help="training horizon t_f, minutes")
    p.add_argument(
        "--l1",
        type=float,
        default=None,
        help="elastic-net strength λ1 (preset reg: the paper's 0.01; see docs/training.md)",
    )
    p.add_argument(
        "--retrain-iterations",
        type=int,
        default=None,
        metavar="N",
        help="a penalised run (preset reg): one stage of N iterations for the retrain on the "
        "selected measurements (default: the same schedule as the penalised run)",
    )
    p.add_argument("--learning-rate", type=float, default=None, help="RMSProp step size")
    p.add_argument(
        "--clip-norm",
        type=float,
        default=None,
        metavar="NORM",
        help="clip each gradient to this global norm before RMSProp (default: no clipping)",
    )
    p.add_argument(
        "--polish",
        type=int,
        default=None,
        metavar="N",
        help="end with N L-BFGS iterations on one fixed sample (docs/training.md; default: none)",
    )
    p.add_argument(
        "--polish-batch",
        type=int,
        default=None,
        metavar="B",
        help="the polish's sample size (default 256)",
    )
    p.add_argument(
        "--polish-horizon",
        type=float,
        default=None,
        metavar="MIN",
        help="the polish's trajectory length t_f, minutes (default: the training horizon)",
    )
    p.add_argument("--checkpoint-every", type=int, default=100, metavar="N")
    p.add_argument("--resume", action="store_true", help="continue from OUT.ckpt")
    p.add_argument(
        "--force", action="store_true", help="overwrite an existing policy or checkpoint"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--processes",
        type=int,
        default=1,
        metavar="N",
        help="data-parallel over N local processes, one core each (distil_jax.parallel)",
    )
    p.set_defaults(func=run)


def load_region_file(path: str, column) -> tuple:
    """``(initial_states, noise_or_None)`` from an operating-region ``.npz`` (module doc)."""
    import numpy as np

    from ..errors import UserInputError

    if os.path.isdir(path):
        inside = os.path.join(path, "region.npz")
        hint = f" (did you mean {inside}?)" if os.path.isfile(inside) else ""
        raise UserInputError(f"region file {path} is a directory, not a .npz file{hint}.")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"region file {path} does not exist.")
    not_npz = (
        f"region file {path} is not a NumPy .npz archive of arrays (the region.npz that "
        "`distil-jax region` writes, or one with an array 'initial_states')."
    )
    try:
        with np.load(path, allow_pickle=False) as f:
            files = list(f.files)
    except Exception:
        raise UserInputError(not_npz) from None
    if "metadata" in files:  # written by distil_jax.region.save_region: use its checked loader
        from ..region import load_region

        reg = load_region(path, column)
        return np.asarray(reg.initial_states), np.asarray(reg.noise)
    try:
        with np.load(path, allow_pickle=False) as f:
            if "initial_states" not in f.files:
                raise UserInputError(
                    f"region file {path} has no array 'initial_states' (found {f.files})."
                )
            states = np.asarray(f["initial_states"])
            noise = np.asarray(f["noise"]) if "noise" in f.files else None
    except UserInputError:
        raise
    except Exception as err:
        raise UserInputError(f"region file {path} is not a readable .npz: {err}") from None
    n = column.n_states
    if states.ndim != 2 or states.shape[1] != n or states.shape[0] == 0:
        raise UserInputError(
            f"region file {path}: initial_states must have shape (N >= 1, {n}); got {states.shape}."
        )
    return states, noise


def _config(args):
    """The training config of the command line (a preset with the flags' overrides)."""
    from ..errors import UserInputError
    from ..training import preset

    overrides = {}
    for name in ("horizon", "l1", "learning_rate", "clip_norm"):
        if getattr(args, name) is not None:
            overrides[name] = getattr(args, name)
    for flag, name in (
        ("polish", "polish_iterations"),
        ("polish_batch", "polish_batch"),
        ("polish_horizon", "polish_horizon"),
    ):
        if getattr(args, flag) is not None:
            overrides[name] = getattr(args, flag)
    for name in ("iterations", "batch", "retrain_iterations"):
        v = getattr(args, name)
        if v is not None and v < 1:
            flag = "--" + name.replace("_", "-")
            raise UserInputError(f"{flag} must be a positive integer; got {v}.")
    config = preset(args.preset).with_overrides(
        iterations=args.iterations, batch=args.batch, **overrides
    )
    if args.retrain_iterations is None:
        return config
    if not config.penalised:
        raise UserInputError(
            "--retrain-iterations applies to a penalised run (--preset reg, or --l1 > 0), "
            "which selects measurements and then retrains on them."
        )
    retrain = ((args.retrain_iterations, config.schedule[-1][1]),)
    return dataclasses.replace(config, retrain_schedule=retrain)


def _checkpoint_path(args) -> str:
    """``OUT.ckpt``, after checking that the run may write ``OUT.eqx``/``.json`` and it."""
    from .._io import check_output_dir
    from ..errors import UserInputError
    from ..policy_io import policy_paths

    leaves, meta = policy_paths(args.out)
    stem = leaves[: -len(".eqx")]  # policy_paths: stem + ".eqx"
    if os.path.basename(stem) in ("", ".", ".."):
        raise UserInputError(f"--out must name a policy file (PATH); got {args.out!r}.")
    check_output_dir(os.path.dirname(os.path.abspath(leaves)), what="the directory of --out")
    # A saved policy is its metadata file (written last); leaves alone are an unfinished save,
    # which the run replaces.
    if not args.force and os.path.exists(meta):
        raise FileExistsError(f"refusing to overwrite the existing policy {leaves}; pass --force.")
    ckpt = stem + ".ckpt"
    if args.resume and not os.path.exists(ckpt):
        raise UserInputError(f"--resume: no checkpoint at {ckpt}.")
    if not args.resume and not args.force and os.path.exists(ckpt):
        _refuse_checkpoint(ckpt)
    return ckpt


def _refuse_checkpoint(ckpt: str) -> None:
    """Raise FileExistsError naming what the existing checkpoint ``ckpt`` is of."""
    from ..errors import UserInputError
    from ..training import checkpoint_progress

    try:
        done, total = checkpoint_progress(ckpt)
        progress = f" ({done} of {total} iterations)"
    except UserInputError:  # not readable as one: still never clobbered
        done, total, progress = 0, None, ""
    if done == total:
        raise FileExistsError(
            f"the checkpoint {ckpt} is of a finished run ({total} iterations) whose policy "
            "files are not there: --resume saves that policy again without training, or "
            "pass --force to start afresh (the checkpoint is then overwritten)."
        )
    raise FileExistsError(
        f"a checkpoint of an unfinished run{progress} exists at {ckpt}: "
        "continue it with --resume, or pass --force to start afresh (the checkpoint is then "
        "overwritten)."
    )


def _initial_states(args, column, announce: bool) -> tuple:
    """``(initial_states, noise_or_None)`` from ``--region``, else open-loop states."""
    import jax

    from ..training import open_loop_states

    if args.region is not None:
        return load_region_file(args.region, column)
    if announce:
        print(
            "distil-jax train: no --region given; using 200 states of short open-loop runs "
            "around the steady state as initial states.",
            file=sys.stderr,
        )
    return open_loop_states(column, jax.random.PRNGKey(args.seed + 7919), 200), None


def run(args) -> int:
    from .. import parallel
    from .._io import output_lock

    # A worker of a `--processes N` run joins the others before any JAX work.
    worker = parallel.initialize()
    config, ckpt = _checked(args)
    if worker:  # its launcher holds the output's lock
        return _run(args, config, ckpt, worker)
    stem = ckpt[: -len(".ckpt")]
    os.makedirs(os.path.dirname(os.path.abspath(stem)), exist_ok=True)  # checked: creatable
    with output_lock(stem, what="--out"):  # one run per output: OUT.lock
        _checkpoint_path(args)  # again, now that no other run can write OUT
        return _run(args, config, ckpt, worker)


def _checked(args):
    """The run's configuration and checkpoint path, every argument checked before any work."""
    from ..errors import UserInputError

    config = _config(args)
    if args.checkpoint_every < 1:
        raise UserInputError(
            "--checkpoint-every must be a positive number of iterations; got "
            f"{args.checkpoint_every}."
        )
    check_seed(args.seed, "--seed")
    return config, _checkpoint_path(args)


def _run(args, config, ckpt: str, worker: bool) -> int:
    import jax

    from .. import parallel
    from ..column import Column
    from ..errors import UserInputError
    from ..policy_io import save_training_result
    from ..training import train

    if args.processes < 1:
        raise UserInputError(f"--processes must be a positive integer; got {args.processes}.")
    if args.processes > 1 and not worker:
        parallel.check_split(config.batch_sizes, args.processes)
        return parallel.launch(["-m", "distil_jax.cli", *args.argv], args.processes)
    rank0 = jax.process_index() == 0
    column = Column()
    states, noise = _initial_states(args, column, announce=rank0)
    result = train(
        column,
        config,
        states,
        seed=args.seed,
        noise_set=noise,
        checkpoint_path=ckpt,
        checkpoint_every=args.checkpoint_every,
        resume=args.resume,
        progress=not args.no_progress,
    )
    if not rank0:  # the same result as process 0's, which saves it
        return 0
    extra = {"region": args.region, "processes": jax.process_count()}
    paths = save_training_result(args.out, result, column=column, extra=extra, force=args.force)
    summary = {
        "policy": paths[0],
        "metadata": paths[1],
        "preset": config.preset,
        "selected_measurements": list(result.selected_names),
        **result.summary(),
    }
    print(json.dumps(summary))
    return 0
