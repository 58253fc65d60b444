"""``distil-jax steady-state``: report the column's steady state (a quick check of an install)."""

from __future__ import annotations

import json

from ._args import floats

__all__ = ["register"]


def register(sub) -> None:
    p = sub.add_parser(
        "steady-state",
        help="print the steady state of the column as JSON",
        description="Solve for the column's steady state and print compositions and holdups.",
    )
    p.add_argument("--u", default=None, metavar="LT,VB", help="inputs (default: nominal)")
    p.add_argument("--d", default=None, metavar="F,zF,qF", help="disturbances (default: nominal)")
    p.add_argument("--n-stages", type=int, default=25)
    p.add_argument("--feed-stage", type=int, default=13)
    p.set_defaults(func=run)


def run(args) -> int:
    import numpy as np

    from ..column import Column
    from ..errors import UserInputError, runtime_message

    col = Column(n_stages=args.n_stages, feed_stage=args.feed_stage)
    u = None if args.u is None else floats(args.u, 2, "--u")
    d = None if args.d is None else floats(args.d, 3, "--d")
    if u is not None:
        lo, hi = col.u_min.tolist(), col.u_max.tolist()
        if not all(lo[i] < u[i] <= hi[i] for i in range(2)):
            raise UserInputError(
                f"--u {args.u}: L_T must lie in ({lo[0]}, {hi[0]}] and V_B in ({lo[1]}, {hi[1]}]."
            )
    if d is not None:
        try:
            col.check_disturbance_values(np.asarray(d), "--d")
        except ValueError as err:
            raise UserInputError(str(err)) from None
    try:
        z = np.asarray(col.steady_state(u, d))
    except Exception as err:  # the solver's loud failure (no steady state, not physical)
        raise UserInputError(
            f"no steady state found at u = {u or 'nominal'}, d = {d or 'nominal'}: "
            f"{runtime_message(err)}"
        ) from None
    n = col.n_stages
    T = np.asarray(col.temperatures(z))
    print(
        json.dumps(
            {
                "x_bottom": float(z[0]),
                "x_top": float(z[n - 1]),
                "x": z[:n].round(6).tolist(),
                "M": z[n:].round(6).tolist(),
                "T": T.round(3).tolist(),
            }
        )
    )
    return 0
