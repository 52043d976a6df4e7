"""The `flowreel` command line: a thin dispatcher over `flowcore.cli.*`.

Each command module exposes `register(subparsers) -> None`, which adds its parser and sets
`func=callable(args) -> int` as the parser default. Errors that are the user's fault derive from
`flowcore.base.errors.FlowreelError` and are printed without a traceback (exit code 2).
"""

from __future__ import annotations

import argparse
import importlib
import sys
import warnings

from flowcore import __version__
from flowcore.base.errors import FlowreelError, InputWarning

# Order is the order shown in `flowreel --help`.
COMMAND_MODULES = [
    "run", "status", "validate", "generate", "edit", "retarget", "render", "check_render",
    "convert", "data", "train", "eval", "study", "prompts", "video",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="flowreel",
        description="Generate, edit and retarget character motion with one conditional flow model; "
        "render videos, comparison pages and user-study stimuli headlessly.",
    )
    parser.add_argument("--version", action="version", version=f"flowreel {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"flowcore.cli.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    shown = warnings.showwarning
    warnings.showwarning = _input_warning_printer(args.command, shown)
    try:
        return int(args.func(args) or 0)
    except FlowreelError as exc:
        print(f"flowreel {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"flowreel {args.command}: interrupted", file=sys.stderr)
        return 130
    finally:
        warnings.showwarning = shown


def _input_warning_printer(command: str, fallback):
    """warnings.showwarning that prints InputWarning (suspicious input files) as one line
    "flowreel CMD: warning: FILE: ..." on stderr, each text once per command (a job's three samples of
    one prompt warn once), and leaves other warnings to `fallback`."""
    seen: set[str] = set()

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, InputWarning):
            text = str(message)
            if text not in seen:
                seen.add(text)
                print(f"flowreel {command}: warning: {text}", file=sys.stderr)
        else:
            fallback(message, category, filename, lineno, file, line)

    return show


if __name__ == "__main__":
    sys.exit(main())
