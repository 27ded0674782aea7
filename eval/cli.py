"""The ``vmnbench`` command line: one subcommand per module in ``eval/commands``.

Each command module defines ``NAME``, ``HELP``, ``add_arguments(parser)`` and
``run(args, config) -> int``. Every subcommand also takes the shared options ``--config``
(a TOML file or a shipped preset's name, ``eval/resources.py``), ``--seed`` and ``--set``;
a command that does not read them says so in its ``--help``, and notes it when one is given.
Bad input ends with a one-line reason and exit status 2; set ``VMNBENCH_DEBUG=1`` to see the
traceback instead.

The program first restarts itself once under a fixed SIMD dispatch (``sim/dispatch.py``), so
that every command computes the same on every x86-64 CPU; ``VMNBENCH_NATIVE_DISPATCH=1``
keeps the CPU's own. ``main(argv)`` called from Python computes in the caller's process.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

from eval.commands import seed_int
from sim import dispatch

# Before torch loads OpenMP: idle OpenMP threads sleep instead of spinning. On a small shared
# machine, spinning threads fight every other process for the cores; VectorMapNet training with
# 2 threads beside one other busy process measured 15 s a step against 1.7 s with 1 thread and
# passive waiting (BENCHMARKS.md). A user's own setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

#: Implemented subcommands, in the order ``--help`` lists them.
COMMAND_MODULES = [
    "eval.commands.generate",
    "eval.commands.train_map",
    "eval.commands.predict_map",
    "eval.commands.train_forecast",
    "eval.commands.evaluate",
    "eval.commands.closed_loop",
    "eval.commands.run",
    "eval.commands.regress",
    "eval.commands.report",
    "eval.commands.viz",
]


#: The commands that read none of the shared options (--config, --seed, --set), with when:
#: their --help says so, and giving one prints a note. The options stay, since every command
#: takes them (a script may pass one config to all), and a given config is still checked.
IGNORES_SHARED = {
    "evaluate": "always",
    "regress": "always",
    "viz": "always",
    "report": "without --real-data",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vmnbench",
        description="Score online vectorized HD maps by their effect on motion forecasting and driving.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module_name in COMMAND_MODULES:
        module = importlib.import_module(module_name)
        command = sub.add_parser(module.NAME, help=module.HELP, description=module.HELP)
        when = IGNORES_SHARED.get(module.NAME)
        note = "" if when is None else f" ({module.NAME} ignores it{'' if when == 'always' else ' ' + when})"
        command.add_argument("--config", metavar="FILE",
                             help="TOML config: a file, or a shipped preset's name "
                                  "(default, quick, large, paper)" + note)
        # None marks "not given" (for the note above); main() makes it 0.
        command.add_argument("--seed", type=seed_int, default=None,
                             help="random seed, 0 to 2**32 - 1 (default: 0)" + note)
        command.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                             help="override a config value, e.g. --set forecast_train.epochs=2 (repeatable)" + note)
        module.add_arguments(command)
        command.set_defaults(handler=module.run)
    return parser


def _ignored_shared(args: argparse.Namespace) -> list[str]:
    """The shared options given to a command that does not read them."""
    when = IGNORES_SHARED.get(args.command)
    if when is None or (when == "without --real-data" and args.real_data is not None):
        return []
    given = {"--config": args.config is not None, "--seed": args.seed is not None, "--set": bool(args.overrides)}
    return [option for option, present in given.items() if present]


def _is_the_program() -> bool:
    """Whether this process is the ``vmnbench`` program (its console script or ``python -m
    eval.cli``), which may be restarted from the start, rather than a caller of ``main``."""
    program = sys.modules.get("__main__")
    spec = getattr(program, "__spec__", None)
    if spec is not None and spec.name == "eval.cli":
        return True
    return os.path.basename(getattr(program, "__file__", None) or "").startswith("vmnbench")


def main(argv: list[str] | None = None) -> int:
    if argv is None and _is_the_program():
        dispatch.reexec_pinned()   # returns where the dispatch is pinned already (or not pinned here)
    from eval.config import load_config
    from eval.resources import resolve_config

    args = build_parser().parse_args(argv)
    ignored = _ignored_shared(args)
    if ignored:
        print(f"vmnbench {args.command}: note: {' and '.join(ignored)} ignored by this command", file=sys.stderr)
    if args.seed is None:
        args.seed = 0
    try:
        if args.config is not None:
            # The file actually read, for the commands that record it (run.json, metrics.json).
            args.config = str(resolve_config(args.config))
        config = load_config(args.config, args.overrides)
        return int(args.handler(args, config) or 0)
    except (ValueError, OSError) as err:
        if os.environ.get("VMNBENCH_DEBUG"):
            raise
        print(f"vmnbench {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"vmnbench {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
