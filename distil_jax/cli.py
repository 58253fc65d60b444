"""The ``distil-jax`` command line.

Each subcommand lives in ``distil_jax/commands/<name>.py`` and provides
``register(subparsers)`` (adds its parser, sets ``func``) — imported lazily so that ``--help`` and
light commands stay fast. Errors a user can fix (bad arguments, malformed files) end with one
line on stderr and exit code 2, never a traceback; set ``DISTIL_JAX_DEBUG=1`` to see tracebacks.
The library's messages name keyword arguments (``force=True``); the line printed names the
command line's flags instead (:func:`cli_words`). Commands and files: docs/cli.md.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from ._version import __version__
from .errors import SolverFailure, UserInputError

__all__ = ["main"]

COMMANDS = ("showcase", "simulate", "train", "region", "reproduce", "mismatch", "steady-state")

#: The library's words for an option, and the flag a command-line user gives instead.
_FLAGS = (
    ("--force (force=True)", "--force"),
    ("force=True", "--force"),
    ("resume=True", "--resume"),
    ("update=True", "--update"),
)


def cli_words(message: str) -> str:
    """``message`` with the library's keyword arguments replaced by the command line's flags."""
    for api, flag in _FLAGS:
        message = message.replace(api, flag)
    return message


class _Parser(argparse.ArgumentParser):
    """argparse's parser, but a usage error is one line (the subcommands' parsers are too)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="distil-jax",
        description=(
            "Closed-loop training of output-feedback NN controllers for a 25-stage distillation "
            "column (Turan & Jäschke), with a CasADi NMPC baseline."
        ),
    )
    parser.add_argument("--version", action="version", version=f"distil-jax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        module = name.replace("-", "_")
        try:
            mod = importlib.import_module(f"distil_jax.commands.{module}")
        except ModuleNotFoundError as err:
            if err.name != f"distil_jax.commands.{module}":
                raise
            continue
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit code. ``argv=None``: the console script (then an
    interrupt ends the process at once, see below)."""
    command = "?"
    try:
        parser = build_parser()
        try:
            args = parser.parse_args(argv)
        except SystemExit as stop:  # --help, --version, or a usage error (one line, see _Parser)
            return stop.code if isinstance(stop.code, int) else 0
        args.argv = list(sys.argv[1:] if argv is None else argv)  # e.g. to start workers
        command = args.command
        if args.command is None:
            parser.print_help()
            return 0
        return int(args.func(args) or 0)
    except (UserInputError, SolverFailure, ValueError, FileNotFoundError, FileExistsError) as err:
        if os.environ.get("DISTIL_JAX_DEBUG"):
            raise
        print(f"distil-jax {command}: error: {cli_words(str(err))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"distil-jax {command}: interrupted", file=sys.stderr)
        if argv is None:
            # Every file is written atomically, so nothing is left half-done; ending here skips
            # the interpreter's teardown, where XLA's threads interrupted mid-work crashed it.
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(130)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
