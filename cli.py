"""The `mldt` command line: one entry point that dispatches to the kit's modules.

Each module that offers commands defines `register(subparsers)`, adding its subcommands with
`set_defaults(run=function)`; the function takes the parsed arguments and returns an exit code.
Modules import their heavy dependencies lazily, so `mldt --help` stays fast.
"""
from __future__ import annotations

import argparse
import importlib
import os
import select
import sys
import warnings

import kit

COMMAND_MODULES = ["datagen", "lidpickle", "mldt", "backends", "runs", "reproduce", "tuning.corpus",
                   "tuning.tune", "course", "tracing"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mldt", description="MLDT reproduction kit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Python's warnings, as a command line shows them: `warning: ...` (kit.warn), not file:line."""
    kit.warn(message)


def main(argv: list[str] | None = None) -> int:
    warnings.showwarning = _show_warning
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "run", None):
        parser.print_help()
        return 2
    try:
        return int(args.run(args) or 0)
    except KeyboardInterrupt:
        print(f"\ninterrupted: mldt {args.command} stopped; what it finished is kept (a run resumes "
              "when the same command is given again)", file=sys.stderr)
        return 128 + 2              # SIGINT's number, as a shell reports a command stopped by Ctrl-C
    except BrokenPipeError:
        if not _stdout_reader_gone():
            raise                   # a socket or a child's pipe broke: a real error, keep the traceback
        # The reader of our stdout left early (`mldt ... | head`): stop quietly, as a C tool killed
        # by SIGPIPE would, and point stdout at devnull so the flush at exit cannot raise again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + 13             # SIGPIPE's number on Linux and macOS


def _stdout_reader_gone() -> bool:
    """True when stdout is a pipe or socket whose reading end is closed (poll reports an error)."""
    if not hasattr(select, "poll"):  # Windows: cannot tell, so do not hide the error
        return False
    try:
        poller = select.poll()
        poller.register(sys.stdout.fileno(), select.POLLOUT)
        return any(events & (select.POLLERR | select.POLLHUP) for _, events in poller.poll(0))
    except (OSError, ValueError):    # stdout closed or not a real file descriptor
        return False


if __name__ == "__main__":
    sys.exit(main())
