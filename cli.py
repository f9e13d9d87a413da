"""The `mldt` command line: one entry point that dispatches to the kit's modules.

Each module that offers commands defines `register(subparsers)`, adding its subcommands with
`set_defaults(run=function)`; the function takes the parsed arguments and returns an exit code.
Modules import their heavy dependencies lazily, so `mldt --help` stays fast.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# evaluate.py also registers `report` and `reproduce` (from reproduce.py).
COMMAND_MODULES = ["datagen", "mldt", "llm", "evaluate", "corpus", "tune", "grade"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mldt", description="MLDT reproduction kit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name == name:      # that part of the kit is not there yet
                continue
            raise
        if hasattr(module, "register"):
            module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "run", None):
        parser.print_help()
        return 2
    return int(args.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
