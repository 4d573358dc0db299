"""The ``tomoseg`` command: dispatches to one module per group of subcommands (imported lazily)."""

from __future__ import annotations

import argparse
import importlib
import sys

# Each module exposes ``register(subparsers)``; it adds its subcommands and sets ``func`` on them.
# ``func(args) -> int`` returns the exit code: 0 ok, 2 bad input, 1 failure.
COMMAND_MODULES = (
    "service.cli_simulate",  # simulate
    "service.cli_reconstruct",  # reconstruct
    "service.cli_serve",  # serve, worker, submit
)

EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT = 0, 1, 2


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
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
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
