"""Argument checks shared by the subcommands (each a one-line UserInputError)."""

from __future__ import annotations

import math

from .. import errors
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
    """A seed every generator takes (:func:`distil_jax.errors.check_seed`), named by its flag."""
    return errors.check_seed(seed, flag)
