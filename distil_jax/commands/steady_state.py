"""``distil-jax steady-state``: report the column's steady state (a quick check of an install)."""

from __future__ import annotations

import json

__all__ = ["register"]


def _floats(text: str, n: int, what: str) -> list[float]:
    from ..errors import UserInputError

    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) != n:
        raise UserInputError(f"{what} must be {n} comma-separated numbers; got {text!r}.")
    return vals


def register(sub) -> None:
    p = sub.add_parser(
        "steady-state",
        help="print the steady state of the column (SPEC §1) as JSON",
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

    col = Column(n_stages=args.n_stages, feed_stage=args.feed_stage)
    u = None if args.u is None else _floats(args.u, 2, "--u")
    d = None if args.d is None else _floats(args.d, 3, "--d")
    z = np.asarray(col.steady_state(u, d))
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
