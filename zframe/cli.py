"""The ``zframe`` command line: ``zframe localize``, ``zframe phantom``, ``zframe bench``,
``zframe demo``.

Exit codes: 0 success; 1 input read but no valid pose found; 2 unusable input or
arguments. Every error is one clear message on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import logging
import sys

from .errors import InputError

__all__ = ["main"]

EXIT_OK, EXIT_NO_POSE, EXIT_BAD_INPUT = 0, 1, 2


class _Parser(argparse.ArgumentParser):
    # argparse exits with 2 on bad arguments already; keep its message format.
    pass


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="zframe", description=__doc__.split("\n\n")[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for register in _SUBCOMMANDS:
        register(sub)
    return parser


# Each entry adds one subcommand parser and sets ``func`` (args -> exit code) on it.
# --- subcommands: begin ---
_SUBCOMMANDS: list = []
# --- subcommands: end ---


def main(argv: list[str] | None = None) -> int:
    parser = _build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="zframe: %(levelname)s: %(message)s",
    )
    try:
        return int(args.func(args))
    except InputError as exc:
        print(f"zframe: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("zframe: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
