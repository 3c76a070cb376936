"""Command line: ``photoimpact COMMAND ...`` (SPEC.md, "Commands").

This module only parses arguments and reports errors. Each command lives in
``photoimpact.commands.<name>`` with two functions, ``add_arguments(parser)`` and
``run(args) -> int``. Bad input raises :class:`~photoimpact.errors.InputError`,
which is printed as one line on stderr with exit status 2 and no traceback.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import sys

from . import __version__
from .errors import InputError

#: Command name -> one-line help. Modules are imported only when their command runs.
COMMANDS = {
    "model": "print the collisional model's predictions for an intruder",
    "synth": "render a synthetic impact video with its ground truth",
    "calibrate": "fit the G2-to-force calibration from frames of loaded grains",
    "process": "frames of one impact in, trajectory.csv and run.json out",
    "fit": "force law, drag coefficients and rotation over many processed runs",
    "study": "the end-to-end study of a recipe: render, process, fit, report",
    "bench": "run time against error on synthetic stacks",
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The argument parser with every command's sub-parser (or only ``only``'s).

    Importing a command module pulls in its stack (the renderer, the fit, ...), so a
    run of one command imports only that one; ``--help`` lists them all.
    """
    parser = argparse.ArgumentParser(
        prog="photoimpact",
        description="High-speed photoelastic video of granular impacts into physics.")
    parser.add_argument("--version", action="version", version=f"photoimpact {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, help_text in COMMANDS.items():
        if only is not None and name != only:
            sub.add_parser(name, help=help_text)
            continue
        try:
            module = importlib.import_module(f"photoimpact.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"photoimpact.commands.{name}":
                raise
            continue  # command not built yet
        p = sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``photoimpact`` console script.

    Returns
    -------
    int
        0 on success, 2 on bad input, 130 when interrupted.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv[0] if argv and argv[0] in COMMANDS else None)
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def leave_alive_at_exit() -> None:
    """Let a process that is about to exit skip collecting what is left alive.

    The interpreter's shutdown would spend ~0.6 s collecting the ~150,000 objects that
    numba, scipy and the pipeline leave alive (measured after one ``process`` run of a
    bench stack); frozen (:func:`gc.freeze`) they are left to the process's end, which
    then takes ~0.1 s. Exit handlers still run. For processes that end right after
    (the console script, the bench's child processes), never for a long-lived caller.
    """
    gc.freeze()


def console_main() -> int:
    """The ``photoimpact`` console script: :func:`main`, then a quick exit
    (:func:`leave_alive_at_exit`). :func:`main` itself freezes nothing, so that callers
    in one long process (the tests) keep collecting.
    """
    status = main()
    leave_alive_at_exit()
    return status


if __name__ == "__main__":  # pragma: no cover
    sys.exit(console_main())
