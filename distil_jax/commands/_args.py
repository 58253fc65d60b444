"""Argument checks shared by the subcommands (each a one-line UserInputError)."""

from __future__ import annotations

import math

from ..errors import UserInputError

__all__ = ["floats", "check_seed"]


def floats(text: str, n: int, what: str) -> list[float]:
    """``n`` comma-separated finite numbers from ``text`` (``what`` names the option)."""
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise UserInputError(f"{what} must be {n} comma-separated finite numbers; got {text!r}.")
    return vals


def check_seed(seed: int, flag: str = "--seed") -> int:
    """A seed the random-number generators take: an integer in [0, 2**63)."""
    if not 0 <= seed < 2**63:
        raise UserInputError(f"{flag} must be an integer in [0, 2**63); got {seed}.")
    return seed
