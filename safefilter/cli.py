"""``safefilter`` command line: the composition root.

Only this module (and the command modules it alone calls) imports across the
four packages. Each subcommand's module exposes ``main(argv) -> int`` and is
imported lazily, so ``safefilter --help`` stays fast and torch is loaded only
by the commands that need it.
"""

from __future__ import annotations

import importlib
import sys

__all__ = ["main", "COMMANDS"]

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
}


def _usage() -> str:
    lines = ["usage: safefilter COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<10} {doc}" for name, (_, doc) in COMMANDS.items()]
    lines += ["", "Run 'safefilter COMMAND --help' for a command's options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``safefilter COMMAND ...`` to the command's module."""
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or args[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"safefilter: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    if name in ("datagen", "train", "simulate"):
        return int(module.main([name, *rest]))
    return int(module.main(rest))


if __name__ == "__main__":
    raise SystemExit(main())
