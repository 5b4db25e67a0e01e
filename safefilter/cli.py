"""``safefilter`` command line: the composition root.

Only this module (and the command modules it alone calls) imports across the
four packages. Each subcommand's module exposes ``main(argv) -> int`` and is
imported lazily, so ``safefilter --help`` stays fast and torch is loaded only
by the commands that need it. Each subcommand builds its own parser
(``build_parser``) from the option helpers below, so an option is spelled,
defaulted and documented the same way in every command that has it.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from solvers.executors import ExecutorOptions

__all__ = [
    "COMMANDS",
    "HelpFormatter",
    "add_executor_options",
    "add_out_option",
    "add_progress_option",
    "add_seed_option",
    "add_workers_option",
    "command_parser",
    "default_workers",
    "executor_options",
    "main",
    "positive_int",
]

COMMANDS: dict[str, tuple[str, str]] = {
    "demo": (
        "safefilter.commands.demo",
        "analytic vehicle demo: 20 starts, metrics table and plot",
    ),
    "datagen": ("learning.commands", "generate D_F, D_c and D_h for a system"),
    "train": ("learning.commands", "train F_θ, π_θ and h_θ from a run folder"),
    "simulate": ("learning.commands", "closed loop with the learned filter"),
    "verify": ("safefilter.commands.verify", "sampling-based ICBF verification report"),
    "solvers": ("safefilter.commands.solver_study", "QP solver comparison study"),
    "benchmark": ("safefilter.commands.benchmark", "the paper's Tables 1–2 against baselines"),
    "export": ("safefilter.commands.export", "the learned filter step of a run as C code"),
}
"""Subcommand name → (module with ``main(argv)``, one-line description)."""

STEP_COMMANDS = ("datagen", "train", "simulate")
"""The commands whose ``main`` takes the command name as ``argv[0]``."""


# ------------------------------------------------------------------ option helpers
class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Descriptions kept as written; every option's help ends with its default, except
    flags and options whose default is None (their help text says what None means)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or isinstance(action.default, bool):
            return action.help
        return super()._get_help_string(action)


def command_parser(prog: str, description: str | None) -> argparse.ArgumentParser:
    """An argument parser for ``safefilter PROG`` with ``HelpFormatter``."""
    return argparse.ArgumentParser(
        prog=f"safefilter {prog}", description=description, formatter_class=HelpFormatter
    )


def default_workers() -> int:
    """The CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def positive_int(text: str) -> int:
    """``argparse`` type: an int ≥ 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def add_workers_option(parser: argparse.ArgumentParser, what: str) -> None:
    """``--workers N``: local worker processes for ``what``; default one per core."""
    parser.add_argument(
        "--workers",
        type=positive_int,
        default=default_workers(),
        help=f"worker processes for {what} (default: %(default)s, the cores available here)",
    )


class _WorkersAction(argparse.Action):
    """Stores ``--workers N`` and notes that it was given (``args.workers_given``)."""

    def __call__(self, parser: Any, namespace: Any, values: Any, option_string: Any = None) -> None:
        setattr(namespace, self.dest, values)
        namespace.workers_given = True


def add_executor_options(
    parser: argparse.ArgumentParser, what: str, default: str = "local"
) -> None:
    """``--executor {local,ray,serial}``, ``--address ADDR`` and ``--workers N`` for ``what``.

    ``default`` is the executor without ``--executor``; ``executor_options(args)`` turns
    the arguments into ``solvers.executors.ExecutorOptions``.
    """
    from solvers.executors import EXECUTOR_KINDS

    if default not in EXECUTOR_KINDS:
        raise ValueError(f"default must be one of {EXECUTOR_KINDS}, got {default!r}")
    parser.add_argument(
        "--executor",
        choices=EXECUTOR_KINDS,
        default=default,
        help=f"where {what} run: local processes, a Ray cluster, or this process",
    )
    parser.add_argument(
        "--address",
        default=None,
        help="--executor ray: the cluster (HOST:PORT, or auto for the one `ray start` left "
        "running here); default: a private Ray instance on this machine",
    )
    parser.add_argument(
        "--workers",
        type=positive_int,
        default=default_workers(),
        action=_WorkersAction,
        help=f"tasks of {what} run at once (default: %(default)s, the cores available here; "
        "with --executor ray, the cluster's CPUs)",
    )
    parser.set_defaults(workers_given=False)


def executor_options(args: argparse.Namespace) -> ExecutorOptions:
    """The ``solvers.executors.ExecutorOptions`` of ``add_executor_options``' arguments."""
    from solvers.executors import ExecutorOptions

    if args.address is not None and args.executor != "ray":
        raise SystemExit(
            f"--address is for --executor ray only, got --executor {args.executor}; "
            "add --executor ray or drop --address"
        )
    workers = args.workers
    if args.executor == "ray" and not args.workers_given:
        workers = None  # the cluster's CPUs, not this machine's
    return ExecutorOptions(kind=args.executor, workers=workers, address=args.address)


def add_progress_option(parser: argparse.ArgumentParser) -> None:
    """``--no-progress``: hide the progress bars (``args.no_progress``)."""
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")


def add_seed_option(parser: argparse.ArgumentParser, help: str = "random seed") -> None:
    """``--seed S`` (int, default 0)."""
    parser.add_argument("--seed", type=int, default=0, help=help)


def add_out_option(parser: argparse.ArgumentParser, default: Path | None, help: str) -> None:
    """``--out DIR``; with ``default=None`` the help text says what the default is."""
    parser.add_argument("--out", type=Path, default=default, help=help)


# ------------------------------------------------------------------ dispatch
def _version() -> str:
    from safefilter import __version__

    return __version__


def _usage() -> str:
    lines = ["usage: safefilter [--version] COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<10} {doc}" for name, (_, doc) in COMMANDS.items()]
    lines += ["", "Run 'safefilter COMMAND --help' for a command's options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``safefilter COMMAND ...`` to the command's module."""
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or args[0] in ("-h", "--help"):
        print(_usage())
        return 0
    if args[0] in ("-V", "--version"):
        print(f"safefilter {_version()}")
        return 0
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"safefilter: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module: Any = importlib.import_module(COMMANDS[name][0])
    if name in STEP_COMMANDS:
        return int(module.main([name, *rest]))
    return int(module.main(rest))


if __name__ == "__main__":
    raise SystemExit(main())
