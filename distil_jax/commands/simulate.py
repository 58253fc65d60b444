"""``distil-jax simulate``: one closed-loop run through a disturbance CSV (docs/cli.md).

The run starts from the equimolar state (docs/model.md, Disturbance sequences). ``--controller``
is ``mpc`` (the NMPC, :class:`distil_jax.nmpc.NMPC`, sampled every 30 s with its output held),
``mpc-ekf`` / ``mpc-ekf-of`` (the NMPC on the estimate of an extended Kalman filter fed the noisy
measurements ``--ekf-measurements``, plain or with integrating input disturbances, the offset-free
form; :class:`distil_jax.EstimatorController`, docs/estimation.md), ``constant:LT,VB``, or the
path of a saved policy. Saved policies are feedback laws trained with
the policy inside the vector field, so they are simulated the same way (continuous closed loop, as
in the studies); a policy with internal states (``StatefulMLPPolicy``) has them integrated with
the column from its initial state. The CSV samples that run every 30 s. The output CSV has the
header ``t,x1..xn,M1..Mn,LT,VB,F,zF,qF`` (inputs as applied to the plant, i.e. after
``--gain-error``) and is written atomically, never over an existing file without ``--force`` (nor
ever over the input sequence or a saved policy), by one run at a time (the run holds the lock file
``OUT.csv.lock`` beside it; a second run to the same ``--out`` is refused); rows every 30 s, and
a last row at ``--t-end`` if that is off the 30 s grid (the run's end, where the objectives are
read). ``--t-end`` may not pass the sequence's last row. The last stdout line is a JSON object
with ``mismatch`` (the gain error and plant parameters simulated, or null),
``cumulative_objective`` (∫ l dt from 15 min; docs/model.md, Objective) and
``total_objective``; for a policy with internal states also ``controller_states``, its states c
at the end of the run (the CSV keeps its columns); for ``mpc-ekf``/``mpc-ekf-of`` also
``estimator_rms`` (RMS of x̂ − x for x_1 and x_n over the samples), ``estimator_step_median_s``,
``nmpc_solve_median_s``, ``nis_median``, ``n_inconsistent``, ``ekf_measurements`` and ``w_hat``
(the offset-free form's input disturbance estimate at the end; null for ``mpc-ekf``).

``--gain-error GL,GV`` and ``--plant-param NAME=VALUE[,NAME=VALUE...]`` (any of the column's
``parameter_names``) make the simulated plant differ from the model while the controller stays
the same (:class:`distil_jax.Mismatch`, docs/mismatch.md); they are checked before any work.

``--noise``: ``none``; ``sample`` (one truncated-normal realisation from ``--seed``, held);
``extreme`` (every entry at ± its bound, signs from ``--seed``). The NMPC receives the exact
state, so noise only affects the measurement-based controllers (the policies and the EKF).
"""

from __future__ import annotations

import json
import os
import re
import sys
from typing import Any, NamedTuple

from ..errors import check_seed
from ._args import floats

__all__ = ["register", "run", "parse_controller"]

DT = 0.5  # minutes between rows (and NMPC samples)

# The EKF's default measurements: the four temperatures with which the offset-free model is
# detectable (docs/estimation.md, "Detectability") at a quarter of the step time of all 30.
EKF_MEASUREMENTS = ("T5", "T10", "T16", "T21")
EKF_CONTROLLERS = {"mpc-ekf": None, "mpc-ekf-of": "input"}  # --controller -> disturbance_model


def register(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="simulate the column under a controller through a disturbance sequence",
        description="Closed-loop run from the equimolar start; writes a CSV every 30 s.",
    )
    p.add_argument(
        "--controller",
        required=True,
        help="mpc | mpc-ekf | mpc-ekf-of | constant:LT,VB | PATH (policy)",
    )
    p.add_argument("--disturbances", required=True, metavar="CSV", help="t,F,zF,qF sequence")
    p.add_argument("--t-end", type=float, default=None, metavar="MIN", help="default: CSV end")
    p.add_argument("--noise", choices=("none", "sample", "extreme"), default="none")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--gain-error", default=None, metavar="GL,GV", help="e.g. 1.1,0.9")
    p.add_argument(
        "--plant-param",
        default=None,
        metavar="NAME=VALUE[,...]",
        help="simulate the plant with these parameters (e.g. alpha=1.6,tau_L=0.07); the "
        "controller keeps the nominal model",
    )
    p.add_argument(
        "--ekf-measurements",
        default=None,
        metavar="NAMES",
        help="mpc-ekf(-of): comma-separated measurements the EKF reads (default "
        + ",".join(EKF_MEASUREMENTS)
        + ")",
    )
    p.add_argument("--out", required=True, metavar="OUT.csv")
    p.add_argument("--force", action="store_true", help="overwrite an existing OUT.csv")
    p.add_argument("--progress", action="store_true", help="progress bar (NMPC runs)")
    p.set_defaults(func=run)


def ekf_measurements(spec: str | None, column) -> tuple[str, ...]:
    """The ``--ekf-measurements`` names (default :data:`EKF_MEASUREMENTS`), checked against the
    column's candidate measurements; UserInputError naming the option otherwise."""
    from ..errors import UserInputError
    from ..measurements import select_measurements

    names = EKF_MEASUREMENTS if spec is None else tuple(n.strip() for n in spec.split(","))
    try:
        return select_measurements(column, names).names
    except ValueError as err:
        raise UserInputError(f"--ekf-measurements {spec}: {err}") from None


def _nmpc_class(spec: str):
    from ..errors import UserInputError

    try:
        from ..nmpc import NMPC
    except ImportError:
        raise UserInputError(
            f"--controller {spec}: the NMPC (distil_jax.nmpc.NMPC) is not available in this "
            "installation."
        ) from None
    return NMPC


def parse_controller(spec: str, column, measurements: str | None = None):
    """``(kind, controller)`` for a ``--controller`` value; kind is mpc, mpc-ekf, mpc-ekf-of,
    constant or policy. ``measurements``: the ``--ekf-measurements`` value (EKF controllers only).
    """
    from ..controllers import ConstantController
    from ..errors import UserInputError

    if measurements is not None and spec not in EKF_CONTROLLERS:
        raise UserInputError(
            f"--ekf-measurements applies to --controller mpc-ekf or mpc-ekf-of, not {spec!r}."
        )
    if spec == "mpc":
        return "mpc", _nmpc_class(spec)(column)
    if spec in EKF_CONTROLLERS:
        names = ekf_measurements(measurements, column)  # checked before anything is built
        _nmpc_class(spec)
        from ..studies import mpc_ekf_controller

        offset_free = EKF_CONTROLLERS[spec] == "input"
        return spec, mpc_ekf_controller(column, names, offset_free=offset_free, dt=DT)
    if spec.startswith("constant:"):
        u = floats(spec[len("constant:") :], 2, "--controller constant:LT,VB")
        lo, hi = column.u_min.tolist(), column.u_max.tolist()
        if not all(lo[i] <= u[i] <= hi[i] for i in range(2)):
            raise UserInputError(
                f"--controller constant:{u[0]},{u[1]} is outside the input bounds "
                f"L_T in [{lo[0]}, {hi[0]}], V_B in [{lo[1]}, {hi[1]}]."
            )
        return "constant", ConstantController(u)
    from ..policy_io import load_policy, policy_paths

    leaves, meta = policy_paths(spec)
    if not (os.path.exists(leaves) or os.path.exists(meta)):
        raise UserInputError(
            f"--controller {spec!r} is neither 'mpc', 'constant:LT,VB' nor a saved policy "
            f"(no {leaves}); the NMPC with an estimator is 'mpc-ekf' or 'mpc-ekf-of'."
        )
    policy, _ = load_policy(spec, column)
    return "policy", policy


class _Run(NamedTuple):
    """One closed-loop run as the command writes it: the rows, the objectives and, for a policy
    with internal states, its states c at the end (empty otherwise)."""

    t: Any
    z: Any
    u: Any
    d: Any
    cumulative: float
    total: float
    c_end: Any


def _checked_end(args, seq) -> float:
    """The run's end in minutes: ``--t-end`` (default the sequence's last row), checked."""
    import numpy as np

    from ..errors import UserInputError

    t_end = float(seq.t_end) if args.t_end is None else float(args.t_end)
    if not (np.isfinite(t_end) and t_end > 0):
        raise UserInputError(f"--t-end must be > 0 minutes; got {args.t_end}.")
    if t_end > float(seq.t_end):
        raise UserInputError(
            f"--t-end {args.t_end} is past the end of {args.disturbances} (its last row, "
            f"t = {float(seq.t_end):g} min, marks the end of the run); give --t-end <= "
            f"{float(seq.t_end):g} or extend the sequence."
        )
    return t_end


def _checked_gain(spec: str | None) -> list[float] | None:
    """The ``--gain-error`` factors (GL, GV), each > 0, or None."""
    from ..errors import UserInputError

    gain = None if spec is None else floats(spec, 2, "--gain-error")
    if gain is not None and not all(g > 0 for g in gain):
        raise UserInputError(f"--gain-error factors must be > 0; got {spec}.")
    return gain


def _checked_mismatch(args, column):
    """The :class:`~distil_jax.Mismatch` of ``--gain-error`` and ``--plant-param``, checked
    against ``column`` (None for neither); UserInputError naming the option otherwise."""
    from ..errors import UserInputError
    from ..mismatch import Mismatch

    gain = _checked_gain(args.gain_error)
    params = {}
    for item in [] if args.plant_param is None else args.plant_param.split(","):
        name, sep, value = (part.strip() for part in item.partition("="))
        try:
            number = float(value)
        except ValueError:
            sep = ""
        if not (sep and name) or name in params:
            raise UserInputError(
                "--plant-param must be NAME=VALUE[,NAME=VALUE...], each name once with a "
                f"number; got {args.plant_param!r}."
            )
        params[name] = number
    if gain is None and not params:
        return None
    mismatch = Mismatch(gain, params or None)
    try:
        mismatch.check(column)
    except ValueError as err:
        raise UserInputError(f"--plant-param {args.plant_param}: {err}") from None
    return mismatch


def _noise(column, kind: str, seed: int):
    """The held measurement noise for ``--noise`` ``kind`` (none, sample or extreme)."""
    import jax

    from ..measurements import NoiseModel

    key = jax.random.PRNGKey(seed)
    noise_model = NoiseModel(column)
    return {
        "none": lambda: noise_model.zeros(),
        "sample": lambda: noise_model.sample(key),
        "extreme": lambda: noise_model.extreme(key),
    }[kind]()


def _mismatch_options(args) -> str:
    """The mismatch's options as given, e.g. ``--gain-error 2,2 --plant-param alpha=1.6``."""
    given = (("--gain-error", args.gain_error), ("--plant-param", args.plant_param))
    return " ".join(f"{flag} {value}" for flag, value in given if value is not None)


def _run_policy(args, column, policy, seq, t_end, noise, mismatch) -> _Run:
    """A saved policy in the continuous closed loop, sampled every ``DT`` for the CSV."""
    import jax.numpy as jnp
    import numpy as np

    from ..closed_loop import COST_START, sample_times, simulate
    from ..errors import SolverFailure

    ts = jnp.asarray(sample_times(0.0, t_end, DT))
    z0 = column.equimolar_state()
    try:
        sol = simulate(
            column, policy, z0, seq, ts, noise=noise, mismatch=mismatch, cost_start=COST_START
        )
    except SolverFailure as err:  # say it in the command line's terms
        reason = "; ".join(err.reasons) or str(err)
        raise SolverFailure(
            f"the closed loop could not be integrated to t = {t_end:g} min ({reason})"
            + (
                f"; with {_mismatch_options(args)} the closed loop may leave the range where "
                "the column model can be integrated."
                if mismatch is not None
                else "."
            )
        ) from None
    t, z, u, d = (np.asarray(a) for a in (sol.ts, sol.zs, sol.us, sol.ds))
    cumulative, total = float(sol.cumulative_objective), float(sol.total_objective)
    return _Run(t, z, u, d, cumulative, total, np.asarray(sol.cs)[-1])


def _run_sampled(args, column, controller, seq, t_end, noise, mismatch) -> _Run:
    """The NMPC (with or without an estimator) or a constant input, sampled every ``DT`` with
    its output held."""
    import equinox as eqx
    import numpy as np

    from ..closed_loop import COST_START, simulate_sampled
    from ..errors import SolverFailure

    try:
        res = simulate_sampled(
            column,
            controller,
            seq,
            column.equimolar_state(),
            t_end,
            dt=DT,
            noise=noise,
            mismatch=mismatch,
            cost_start=COST_START,
            progress=args.progress,
        )
    except eqx.EquinoxRuntimeError as err:  # the EKF's checks (docs/estimation.md, "Failures")
        times = getattr(controller, "records", {}).get("t", [])
        after = f" after t = {times[-1]:g} min" if times else ""
        found = re.findall(r"EquinoxRuntimeError: (ExtendedKalmanFilter: .*)", str(err))
        reason = found[-1].strip() if found else ""
        raise SolverFailure(
            f"--controller {args.controller}: the estimator stopped the run{after}"
            + (f" ({reason})" if reason else ".")
        ) from None
    empty = np.zeros((0,))
    return _Run(res.t, res.z, res.u, res.d, res.cumulative_objective, res.total_objective, empty)


def _write_csv(path: str, column, run: _Run) -> int:
    """Write the run's rows to ``path`` atomically (header in the module doc); returns the count."""
    import io

    import numpy as np

    from .._io import atomic_write

    n = column.n_stages
    header = (
        ["t"]
        + [f"x{i}" for i in range(1, n + 1)]
        + [f"M{i}" for i in range(1, n + 1)]
        + ["LT", "VB", "F", "zF", "qF"]
    )
    table = np.column_stack([run.t, run.z, run.u, run.d])
    buf = io.StringIO()
    np.savetxt(buf, table, delimiter=",", fmt="%.10g", header=",".join(header), comments="")
    atomic_write(path, buf.getvalue(), make_dirs=False)
    return int(table.shape[0])


def _warn(message: str) -> None:
    print(f"distil-jax simulate: warning: {message}", file=sys.stderr)


def _check_out(args) -> None:
    from .._io import check_output_file

    check_output_file(
        args.out, what="--out", force=args.force, protect=(args.disturbances,), force_word="--force"
    )


def run(args) -> int:
    """``distil-jax simulate`` (module doc): every check before the run, then the run, the CSV
    and the JSON line on stdout, holding ``OUT.csv.lock`` throughout (one writer per output: a
    second run to the same ``--out`` is refused); returns the exit code."""
    from .._io import output_lock

    _check_out(args)  # the location is writable (a probe file), before the lock file is made
    check_seed(args.seed, "--seed")
    with output_lock(args.out, what="--out"):
        _check_out(args)  # again as the one writer: a run that just ended may have written it
        return _simulate(args)


def _simulate(args) -> int:
    """The checks of the inputs, the run, the CSV and the report (:func:`run`)."""
    from ..closed_loop import COST_START
    from ..column import Column
    from ..disturbances import read_disturbances

    column = Column()
    seq = read_disturbances(args.disturbances)
    t_end = _checked_end(args, seq)
    mismatch = _checked_mismatch(args, column)
    kind, controller = parse_controller(args.controller, column, args.ekf_measurements)
    noise = _noise(column, args.noise, args.seed)
    simulate_one = _run_policy if kind == "policy" else _run_sampled
    result = simulate_one(args, column, controller, seq, t_end, noise, mismatch)
    rows = _write_csv(args.out, column, result)
    report = {
        "controller": args.controller,
        "out": args.out,
        "t_end": t_end,
        "rows": rows,
        "noise": args.noise,
        "gain_error": None
        if mismatch is None or mismatch.gain is None
        else mismatch.to_json()["gain"],
        "mismatch": None if mismatch is None else mismatch.to_json(),
        "cumulative_objective": result.cumulative,
        "total_objective": result.total,
        "objective_from": COST_START,
    }
    if result.c_end.size:
        report["controller_states"] = result.c_end.tolist()
    if t_end <= COST_START:
        _warn(
            f"the run ends at t = {t_end:g} min, before the objective starts "
            f"(t = {COST_START:g} min): cumulative_objective is 0."
        )
    nmpc = None
    if kind == "mpc":
        nmpc = controller
    elif kind in EKF_CONTROLLERS:
        nmpc = controller.nmpc
        report.update(_estimator_report(controller))
    if nmpc is not None:
        report["nmpc"] = nmpc.summary()
        if nmpc.n_failures:
            _warn(
                f"{nmpc.n_failures} NMPC solves failed (the previous input was held); "
                "see the 'nmpc' entry."
            )
    print(json.dumps(report, default=float))
    return 0


def _estimator_report(controller) -> dict:
    """The JSON entries of an EKF + NMPC run (module doc), from ``controller.summary()``."""
    import numpy as np

    summary = controller.summary()
    w_hat = controller.records["w_hat"]
    return {
        "ekf_measurements": list(controller.estimator.measurement_names),
        "estimator_rms": summary["estimator_rms_error"],
        "estimator_step_median_s": summary["estimator_seconds_median"],
        "nmpc_solve_median_s": summary["nmpc"]["wall_time_median"],
        "nis_median": summary["nis_median"],
        "n_inconsistent": summary["n_inconsistent"],
        "w_hat": np.asarray(w_hat[-1]).tolist() if w_hat and len(w_hat[-1]) else None,
    }
