"""The ``tomoseg`` command: dispatches to one module per group of subcommands (imported lazily)."""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import NoReturn

# Each module exposes ``register(subparsers)``; it adds its subcommands and sets ``func`` on them.
# ``func(args) -> int`` returns the exit code: 0 ok, 2 bad input, 1 failure.
COMMAND_MODULES = (
    "service.cli_simulate",  # simulate
    "service.cli_reconstruct",  # reconstruct
    "service.cli_serve",  # serve, worker, submit
)

EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT = 0, 1, 2


class OneLineErrors(argparse.ArgumentParser):
    """Usage errors as one line on stderr (exit 2), like every other bad input of the CLI."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    # Subcommand parsers are created with the parent's class, so they inherit the one-line errors.
    parser = OneLineErrors(
        prog="tomoseg",
        description="Tomographic reconstruction and direct segmentation from limited data.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_BAD_INPUT
    try:
        return int(args.func(args))
    except BrokenPipeError:
        # The reader closed early (``| head``): stop quietly, without a traceback at exit.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_FAILURE


if __name__ == "__main__":
    sys.exit(main())
