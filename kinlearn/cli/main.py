"""The ``kinlearn`` command. Each sub-command lives in its own module under ``kinlearn.cli``.

Exit codes (DESIGN.md): 0 success, 2 bad input, 1 a failure while running, 130 interrupted.
Errors print as one line on stderr, without a traceback (``--debug`` shows it).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from kinlearn import __version__
from kinlearn.errors import KinlearnError

# Modules that each add one or more sub-commands through ``register(subparsers)``.
COMMAND_MODULES = ("inspect", "collect", "fit", "execute", "driver")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse's own bad-input path: one line, exit 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="kinlearn",
        description="Learn a robot's forward kinematics in SE(3) (AugNet) and drive it with it.",
    )
    parser.add_argument("--version", action="version", version=f"kinlearn {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMAND_MODULES:
        importlib.import_module(f"kinlearn.cli.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.debug else logging.INFO if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KinlearnError as err:
        if args.debug:
            raise
        print(f"kinlearn {args.command}: error: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print(f"kinlearn {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
