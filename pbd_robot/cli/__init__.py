"""``pbd-robot`` command line. Thin: parse, call the library, report.

Each module in this package adds its commands through ``register(commands, groups)``:
``commands`` is the top-level subparsers object, ``groups`` maps the shared command
groups (``calibrate``, ``bench``, ``tool``) to theirs. A command sets ``run=func``;
``func(args) -> int`` returns the exit code. Library errors (:class:`PbdError`) become
one line on stderr and a non-zero exit; Ctrl-C exits 130.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import traceback

from ..errors import InputError, PbdError

# Modules that add commands, in help order.
COMMAND_MODULES = ("tracking", "stereo", "handeye", "kinematics", "sim", "planning", "edit", "simcontroller", "replay", "teach",
                   "standin_demo", "serve")

EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_INTERNAL = 3
EXIT_INTERRUPTED = 130


class Parser(argparse.ArgumentParser):
    """An ArgumentParser that never takes an abbreviation for an option (argparse's default
    would read ``--tcp 200`` as ``--tcp-speed-mm-s 200``: for a program that moves an arm a
    guessed option is an error). Subparsers are made of the parser's own class, so every
    command's parser is one too."""

    def __init__(self, *args, **kwargs):
        kwargs["allow_abbrev"] = False
        super().__init__(*args, **kwargs)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="pbd-robot",
        description="Programming by demonstration for robot cells: teach with the tracked tool, check, rehearse, replay.",
    )
    parser.add_argument("--debug", action="store_true", help="show a traceback on internal errors")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    groups = {}
    for name, help_text in (("tool", "the teaching tool"),
                            ("calibrate", "stereo and camera-to-robot calibration"),
                            ("bench", "benchmarks: print a table and write JSON")):
        group = commands.add_parser(name, help=help_text)
        groups[name] = group.add_subparsers(dest=f"{name}_command", required=True, metavar="WHAT")
    for module_name in COMMAND_MODULES:
        importlib.import_module(f"{__name__}.{module_name}").register(commands, groups)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    debug = args.debug or bool(os.environ.get("PBD_ROBOT_DEBUG"))
    try:
        return int(args.run(args) or 0)
    except PbdError as e:
        print(f"pbd-robot: error: {e}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("pbd-robot: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        return EXIT_ERROR
    except Exception as e:  # a bug: still one line for the operator, the traceback on request
        if debug:
            traceback.print_exc()
        print(f"pbd-robot: internal error: {type(e).__name__}: {e} (run with --debug for the traceback; please report it)",
              file=sys.stderr)
        return EXIT_INTERNAL


def input_path(text: str) -> str:
    """argparse type for an input file that must exist."""
    if not os.path.exists(text):
        raise argparse.ArgumentTypeError(f"{text}: no such file")
    return text


__all__ = ["main", "build_parser", "InputError"]
