"""Exceptions a user can act on (the CLI prints them as one line)."""

__all__ = ["UserInputError", "SolverFailure"]


class UserInputError(ValueError):
    """Bad input from the user: a malformed file, a wrong option, a name that does not exist."""


class SolverFailure(RuntimeError):
    """A numerical solver failed (the message says which run and why)."""
