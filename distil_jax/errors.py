"""Exceptions a user can act on (the CLI prints them as one line)."""

__all__ = ["UserInputError", "SolverFailure"]


class UserInputError(ValueError):
    """Bad input from the user: a malformed file, a wrong option, a name that does not exist."""


class SolverFailure(RuntimeError):
    """A numerical solver failed (the message says which run and why; ``reasons``: the solver's
    own messages, when known)."""

    def __init__(self, message: str, reasons: tuple[str, ...] = ()):
        super().__init__(message)
        self.reasons = tuple(reasons)
