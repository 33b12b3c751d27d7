"""The ``kinlearn`` command. Each sub-command lives in its own module under ``kinlearn.cli``.

Exit codes (DESIGN.md): 0 success, 2 bad input, 1 a failure while running, 130 interrupted
(Ctrl-C), 143 terminated (SIGTERM), 141 output closed early (a pipe into ``head``). Errors
print as one line on stderr, without a traceback (``--debug`` shows it).

Vectors on the command line may start with a minus sign: ``--q -0.5,0.3`` is the value
``-0.5,0.3``, not an unknown option (argparse alone only knows ``-0.5``).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import re
import signal
import sys

from kinlearn import __version__
from kinlearn.errors import KinlearnError, Terminated

# Modules that each add one or more sub-commands through ``register(subparsers)``.
COMMAND_MODULES = ("inspect", "collect", "fit", "execute", "driver")

#: a number or comma-separated numbers with a leading minus: a value, never an option
_NEGATIVE_VALUES = re.compile(
    r"^-(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?(?:,\s*[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)*$"
    r"|^-(?:inf|nan|infinity)$",
    re.IGNORECASE,
)
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE, what a shell reports for `cmd | head`


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        # argparse treats "-0.5,0.3" as an option unless it matches this (CPython's own
        # matcher accepts only "-5" and "-0.5"; no kinlearn option looks like a number)
        self._negative_number_matcher = _NEGATIVE_VALUES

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


def _terminate(signum, frame):
    raise Terminated


def _silence_stdout() -> None:
    """After a broken pipe: later writes (and the flush at exit) go nowhere."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):  # no real file descriptor (tests)
        pass
    sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - lives until exit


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
    previous = None
    if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        try:  # SIGTERM stops like Ctrl-C (commands that drive a robot stop it first)
            previous = signal.signal(signal.SIGTERM, _terminate)
        except ValueError:  # not the main thread
            previous = None
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, not at exit
        return code
    except KinlearnError as err:
        if args.debug:
            raise
        print(f"kinlearn {args.command}: error: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print(f"kinlearn {args.command}: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        print(f"kinlearn {args.command}: terminated", file=sys.stderr)
        return Terminated.exit_code
    except BrokenPipeError:
        _silence_stdout()
        return EXIT_BROKEN_PIPE
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
