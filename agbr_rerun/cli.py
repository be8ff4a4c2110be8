"""`agbr` command line. It only wires stages: parse arguments, call the stage, print, set the exit code."""
from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

# Each entry adds one subcommand: it receives the subparsers object and must set `func=` via
# `parser.set_defaults(func=...)`; `func(args) -> int` returns the exit status.
_COMMANDS: list[Callable[[argparse._SubParsersAction], None]] = []


def command(add: Callable[[argparse._SubParsersAction], None]):
    _COMMANDS.append(add)
    return add


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="agbr", description="Mocap to MCAP, A-GBR motility-map models and Rerun recordings."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in _COMMANDS:
        add(sub)
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


# --- subcommands: one block each, in pipeline order -------------------------------------------


if __name__ == "__main__":
    sys.exit(main())
