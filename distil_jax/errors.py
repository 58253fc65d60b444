"""Exceptions a user can act on (the CLI prints them as one line), and checks that raise them."""

__all__ = ["UserInputError", "SolverFailure", "check_seed", "runtime_message", "SEED_LIMIT"]

#: Seeds are integers in [0, SEED_LIMIT): every generator of the package (NumPy's, JAX's keys,
#: seeds derived by adding an offset) takes them.
SEED_LIMIT = 2**32


class UserInputError(ValueError):
    """Bad input from the user: a malformed file, a wrong option, a name that does not exist."""


class SolverFailure(RuntimeError):
    """A numerical solver failed (the message says which run and why; ``reasons``: the solver's
    own messages, when known)."""

    def __init__(self, message: str, reasons: tuple[str, ...] = ()):
        super().__init__(message)
        self.reasons = tuple(reasons)


def check_seed(seed, what: str = "seed") -> int:
    """``seed`` if it is an integer in [0, :data:`SEED_LIMIT`), else a :class:`UserInputError`."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < SEED_LIMIT:
        raise UserInputError(f"{what} must be an integer in [0, 2**32); got {seed!r}.")
    return seed


def runtime_message(err: BaseException) -> str:
    """The message of a (possibly Equinox runtime) error without JAX's and Equinox's framing.

    ``eqx.error_if`` raises an error whose text starts with stack boilerplate ("Above is the
    stack outside of JIT...") and ends with debugging tips; this returns the message between.
    """
    text = str(err).strip()
    marker = "EquinoxRuntimeError: "
    if marker in text:
        return text.split(marker, 1)[1].split("\n\n", 1)[0].strip()
    return text.splitlines()[0] if text else type(err).__name__
