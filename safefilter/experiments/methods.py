"""The benchmark's methods by name: ``build(method, ...) -> (system, controller)``.

The rows of the paper's Tables 1–2 and their extensions (see ``safefilter benchmark
--help`` for the list): the oracle ICBF filter, the learned filters of a trained run
(``learning``), NMPC and the ORCA-MAPF and CADRL baselines. Part of the paper's
experiments, a client of the library: it may import ``learning`` (lazily, so the
oracle and baseline rows need no torch).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from pathlib import Path
from typing import Any

from safefilter.filter import ICBFFilter
from safefilter.integral_law import TrackingLaw
from safefilter.navigation.supervisor import (
    DeadlockSupervisor,
    EscapeRule,
    GoalSwitchingPolicy,
    StallDetector,
)
from safefilter.oracle import oracle_filter
from safefilter.systems.registry import make_system

__all__ = [
    "ALL_METHODS",
    "COMPILED_VARIANTS",
    "FILTER_VARIANTS",
    "PAPER_NAMES",
    "SUPERVISOR_SETTINGS",
    "available_methods",
    "build",
    "compiled_precision",
    "compiled_step_available",
    "learned_step",
    "run_fingerprint",
]

SUPERVISED_FILTER_VARIANTS = (
    "learned-cf",
    "learned-qp",
    "learned-qp-osqp",
    "learned-paper",
    "learned-struct-cf",
    "learned-struct-qp",
)
FILTER_VARIANTS = (
    *SUPERVISED_FILTER_VARIANTS[:1],
    "learned-cf-numpy",
    *SUPERVISED_FILTER_VARIANTS[1:],
)
COMPILED_VARIANTS = ("learned-cf", "learned-paper")
"""Rows whose closed-form step runs as generated C (``learning.export.compile_filter``)
where casadi and a C compiler are available."""
COMPILED_PRECISION = {"vehicle": "float32"}
"""The compiled step's arithmetic per system (float64 elsewhere). [choice] Measured with
``python bench/compiled_step.py runs/SYSTEM-paper --points 10000`` (docs/deployment.md):
on the vehicle float32 (every quantity a C float) moves the next input by at most 3.7e-6
against numpy (float64: 5.9e-15), no guard decision differs; on the quadrotor-pendulum
by up to 5.0e-2 with one guard decision differing (the closed form divides by
‖∂h/∂u‖², small there), so the quadrotors keep float64."""


def compiled_precision(system_name: str) -> str:
    """The compiled step's precision for ``system_name`` (COMPILED_PRECISION, else float64)."""
    return COMPILED_PRECISION.get(system_name, "float64")


ALL_METHODS = (
    "oracle",
    "oracle+sup",
    "oracle-pi",
    "oracle-pi+sup",
    *FILTER_VARIANTS,
    *(f"{m}+sup" for m in SUPERVISED_FILTER_VARIANTS),
    "nmpc",
    "orca-mapf",
    "cadrl",
)
PAPER_NAMES = {
    "nmpc": "NMPC",
    "orca-mapf": "ORCA-MAPF",
    "cadrl": "CADRL",
    "learned-cf": "Ours",
    "learned-struct-cf": "Ours",
}
ORACLE_SETTINGS = {"vehicle": dict(alpha=5.0, gamma=5.0)}
"""docs/design.md §4: α = 5 and γ₀ = 5 (γ₀ ≥ α, else the state creeps inside)."""


@functools.lru_cache(maxsize=4)
def _load(run_dir: str) -> Any:
    import torch

    from learning.checkpoints import load_run

    torch.set_num_threads(1)
    return load_run(run_dir)


SUPERVISOR_STALL = StallDetector()
"""The ``+sup`` rows' stall detector."""

SUPERVISOR_ESCAPE = EscapeRule(side="rollout")
"""The ``+sup`` rows' escape rule: the rollout search over the default candidates."""

SUPERVISOR_GOAL_TOLERANCE = 0.05
"""The ``+sup`` rows' supervisor goal tolerance (m)."""

SUPERVISOR_SETTINGS: dict[str, Any] = {
    "goal_tolerance": SUPERVISOR_GOAL_TOLERANCE,
    "stall": dataclasses.asdict(SUPERVISOR_STALL),
    "escape": dataclasses.asdict(SUPERVISOR_ESCAPE),
}
"""The ``+sup`` rows' ``DeadlockSupervisor`` options, every field (JSON-able); part of
the rows' record config, so records made under another supervisor are not reused."""


def _supervise(system: Any, filt: ICBFFilter, policy: GoalSwitchingPolicy, dt: float) -> Any:
    return DeadlockSupervisor(
        system,
        filt,
        policy,
        dt=dt,
        stall=SUPERVISOR_STALL,
        escape=SUPERVISOR_ESCAPE,
        goal_tolerance=SUPERVISOR_GOAL_TOLERANCE,
    )


def _oracle_controller(
    system: Any, system_name: str, policy: Any, dt: float, sup: bool, gain: float = 10.0
) -> Any:
    """The oracle rows' controller around ``policy`` (with the deadlock supervisor when
    ``sup``): ``safefilter.oracle.oracle_filter`` with ORACLE_SETTINGS."""
    cfg = ORACLE_SETTINGS.get(system_name, dict(gamma=5.0))
    filt = oracle_filter(
        system, policy, dt=dt, alpha=cfg.get("alpha"), gamma=cfg["gamma"], gain=gain
    )
    return _supervise(system, filt, policy, dt) if sup else filt.step


def build(
    method: str,
    *,
    system_name: str,
    obstacles: int | None,
    seed: int,
    run_dir: str | None,
    dt: float,
) -> tuple[Any, Any]:
    """``(system, controller)`` for ``method`` (module-level, so it pickles for workers)."""
    system = make_system(system_name, obstacles=obstacles, seed=seed)
    base, sup = method.removesuffix("+sup"), method.endswith("+sup")
    if base == "oracle-pi":  # the oracle's model and barrier, the learned run's π_θ
        if run_dir is None:
            raise SystemExit(f"method {method!r} needs --run RUN_DIR (a trained run folder)")
        from learning.learned_filter import numpy_adapters

        run = _load(run_dir)
        pi: Any = numpy_adapters(run.dynamics, run.policy, run.barrier)[1]
        if sup:
            pi = GoalSwitchingPolicy.for_system(pi, run.system)
        return run.system, _oracle_controller(run.system, system_name, pi, dt, sup, run.gain)
    if base == "oracle":
        nominal = system.nominal()
        policy: Any = GoalSwitchingPolicy.for_system(nominal, system) if sup else nominal
        return system, _oracle_controller(system, system_name, policy, dt, sup)
    if base in FILTER_VARIANTS:
        if run_dir is None:
            raise SystemExit(f"method {method!r} needs --run RUN_DIR (a trained run folder)")
        from learning.learned_filter import (
            STRUCTURED_GAMMA,
            guard_options,
            numpy_adapters,
            run_barrier,
        )

        run = _load(run_dir)
        system = run.system
        structured = base.startswith("learned-struct")
        kind = "structured" if structured else "network"
        barrier_module = run_barrier(run, kind)
        multi = base == "learned-struct-qp"  # the QP keeps the rows apart, like the oracle
        dyn, pol, barrier = numpy_adapters(
            run.dynamics,
            run.policy,
            barrier_module,
            structured_rows="multi" if multi else "softmin",
        )
        if sup:
            pol = GoalSwitchingPolicy.for_system(pol, system)
        opts: dict[str, Any] = dict(dt=run.dt, gamma=STRUCTURED_GAMMA if structured else run.gamma)
        if base in ("learned-cf", "learned-cf-numpy", "learned-struct-cf"):
            opts["mode"] = "closed_form"
        elif base in ("learned-qp", "learned-struct-qp"):
            opts.update(mode="qp")
        elif base == "learned-qp-osqp":
            opts.update(mode="qp", solver="osqp_direct")
        else:
            opts.update(mode="closed_form", input_update="paper")
        filt: Any = ICBFFilter(
            dyn,
            barrier,
            TrackingLaw(pol, dyn, run.gain),
            **guard_options(system, kind),
            **opts,
        )
        if learned_step(method) == "compiled":
            from learning.export import compile_filter

            filt = compile_filter(filt, precision=compiled_precision(system_name))
        # the filter itself (not its bound step): _record calls its reset() per start
        return system, (_supervise(system, filt, pol, run.dt) if sup else filt)
    if base == "nmpc":
        from safefilter.navigation.nmpc import NMPC

        return system, NMPC(system, dt=dt, horizon=20, constraints="baseline")
    if base in ("orca-mapf", "cadrl"):
        from safefilter.navigation.baselines import make_baseline

        return system, make_baseline(base.replace("-", "_"), system)
    raise SystemExit(f"unknown method {method!r}; choose from {', '.join(ALL_METHODS)}")


def learned_step(method: str) -> str | None:
    """``"compiled"`` where ``method`` runs the generated C step (a ``COMPILED_VARIANTS``
    row, with casadi and a C compiler available), ``"numpy"`` for the other learned rows,
    None for the rest."""
    base = method.removesuffix("+sup")
    if base not in FILTER_VARIANTS:
        return None
    if base in COMPILED_VARIANTS:
        return "compiled" if compiled_step_available() else "numpy"
    return "numpy"


def compiled_step_available() -> bool:
    """True where ``learning.export.compile_filter`` can build a step: casadi is
    installed and a C compiler is on PATH (``learning.export.c_compiler``)."""
    try:
        from learning.export import c_compiler
    except ImportError:
        return False
    return c_compiler() is not None


def available_methods(
    methods: list[str], run_dir: str | None, system_name: str = "vehicle"
) -> tuple[list[str], list[str]]:
    from safefilter.navigation.baselines import available_baselines

    have = set(available_baselines())
    keep, skipped = [], []
    for m in methods:
        base = m.removesuffix("+sup")
        if (base in FILTER_VARIANTS or base == "oracle-pi") and (
            run_dir is None or not Path(run_dir, "models").exists()
        ):
            skipped.append(f"{m}: no trained run at {run_dir} (run `safefilter train` first)")
        elif base.startswith("learned-struct") and system_name != "vehicle":
            skipped.append(f"{m}: the structured barrier needs relative degree 1 (vehicle only)")
        elif base in ("orca-mapf", "cadrl") and base.replace("-", "_") not in have:
            skipped.append(f"{m}: its package is missing (pip install 'safefilter[baselines]')")
        else:
            keep.append(m)
    return keep, skipped


def run_fingerprint(run_dir: str | Path) -> str | None:
    """SHA-256 of a trained run's ``run.json`` and ``models/*.pt`` (None if absent): the
    learned rows' records are reused only for the same trained networks."""
    root = Path(run_dir)
    files = [root / "run.json", *sorted((root / "models").glob("*.pt"))]
    files = [f for f in files if f.exists()]
    if not files:
        return None
    digest = hashlib.sha256()
    for f in files:
        digest.update(f.name.encode())
        digest.update(f.read_bytes())
    return digest.hexdigest()
