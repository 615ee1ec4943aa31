"""The ``ctbot`` command line: one module per sub-command in this package.

Each module defines ``add_parser(subparsers)`` which registers its sub-command and
sets ``func(args) -> int`` (the exit status). Heavy imports happen inside ``func``
so that ``ctbot --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from ctbot import __version__
from ctbot.errors import CtbotError

# Sub-command modules, in the order --help lists them. A module that is missing
# (a later issue not landed yet) is simply not offered.
_COMMANDS = ["simulate", "register", "design", "robot", "plan", "control", "serve", "estop", "demo"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ctbot",
        description="CT-guided robotic needle placement: simulate, detect, register, plan, drive.",
    )
    parser.add_argument("--version", action="version", version=f"ctbot {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging on stderr (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMANDS:
        try:
            mod = importlib.import_module(f"ctbot.cli.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"ctbot.cli.{name}":
                continue
            raise
        mod.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = [logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)]
    logging.basicConfig(level=level, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args.func(args) or 0)
    except CtbotError as e:
        print(f"ctbot {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # the reader went away (`ctbot ... | head`): not an error of ours
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
