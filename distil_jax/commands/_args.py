"""Argument checks shared by the subcommands (each a one-line UserInputError)."""

from __future__ import annotations

import math

from ..errors import UserInputError

__all__ = ["floats"]


def floats(text: str, n: int, what: str) -> list[float]:
    """``n`` comma-separated finite numbers from ``text`` (``what`` names the option)."""
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise UserInputError(f"{what} must be {n} comma-separated finite numbers; got {text!r}.")
    return vals
