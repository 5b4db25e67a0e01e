"""Fuzz ``ICBFFilter.step`` and ``.filter`` with NaN, ±inf, huge and tiny inputs.

The filter's promises (docs/design.md §2.1): it never returns a non-finite input,
never raises anything but ``ProblemError`` on bad input, and never falls back
silently. Each fuzzed call draws a case (a built-in system from
``safefilter.systems.make_system``, the adaptive cruise control, a small torch
barrier on the vehicle, or the learned filter on random-weight networks of
``learning.networks``; ``step`` under a tracking law or ``filter`` of a nominal;
a solver and mode; guards or none) and arguments whose entries are replaced, at
random, by one of ``SPECIAL_VALUES``; now and then an argument of the wrong
length. A call is counted as

- ``ok``: finite ``u_next`` and ``v``, and a result that is not a fallback;
- ``fallback``: finite output, ``result.fallback`` or ``result.flags``, and a
  non-empty message;
- ``problem_error``: ``ProblemError`` (bad shapes; any bad input with ``strict``);
- ``non_finite``, ``silent_fallback``, ``other_exception``: broken promises, each
  with a few examples.

Usage: ``python bench/filter_fuzz.py --steps 50000 --seed 0 --out out/fuzz/filter.json``
(the counts as JSON, written atomically by ``solvers.atomic_io``). The test
``tests/test_filter_fuzz.py`` runs the same harness on a few thousand calls.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import safefilter as sf
from safefilter.systems import SYSTEM_NAMES, make_system
from solvers import available_solvers
from solvers.atomic_io import atomic_write_json
from solvers.exceptions import ProblemError

SPECIAL_VALUES = (
    np.nan,
    np.inf,
    -np.inf,
    1e300,
    -1e300,
    1e-300,
    -1e-300,
    5e-324,
    0.0,
    1e12,
    -1e12,
)
"""Entries a fuzzed argument may take in place of a sampled one."""

BROKEN = ("non_finite", "silent_fallback", "other_exception")
"""Outcomes that break a promise of the filter."""


@dataclass
class Case:
    """One filter to fuzz: ``call(x, u)`` is its ``step`` or ``filter``; ``sample()``
    gives a plausible (x, u) of shapes (n,), (m,)."""

    name: str
    filt: Any
    call: Callable[[Any, Any], tuple[np.ndarray, Any]]
    sample: Callable[[np.random.Generator], tuple[np.ndarray, np.ndarray]]
    n: int
    m: int


def _system_parts(name: str) -> tuple[Any, Any, Any, Callable[[np.ndarray], np.ndarray]]:
    """(system, dynamics, barrier, nominal policy) for a built-in system."""
    if name == "acc":
        acc = sf.AdaptiveCruiseControl()
        return acc, acc.dynamics, acc.analytic_barrier(), acc.nominal
    system = make_system(name)
    nominal = getattr(system, "nominal", None)
    policy = nominal() if callable(nominal) else (lambda x: np.zeros(system.input_dim))
    return system, system.dynamics, system.analytic_barrier(), policy


def _sampler(system: Any) -> Callable[[np.random.Generator], tuple[np.ndarray, np.ndarray]]:
    box, input_set = system.state_box(), system.input_set

    def sample(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        return box.sample(1, rng)[0], input_set.sample(1, rng)[0]

    return sample


def _torch_case(rng: np.random.Generator) -> Case | None:
    """A one-row torch barrier ``h = 0.25 − ‖u‖² + MLP(x, u)/10`` on the vehicle."""
    try:
        import torch

        from safefilter.torch_models import TorchBarrier
    except ImportError:
        return None
    torch.manual_seed(int(rng.integers(1 << 31)))
    net = torch.nn.Sequential(torch.nn.Linear(5, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))

    class Head(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = net

        def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
            z = torch.cat([x, u], dim=-1)
            return 0.25 - (u * u).sum(-1) + 0.1 * self.net(z)[:, 0]

    vehicle = sf.Vehicle()
    filt = sf.ICBFFilter(
        vehicle.dynamics,
        TorchBarrier(Head().double(), dtype=torch.float64),
        vehicle.tracking_law(),
        dt=0.05,
        gamma=5.0,
        mode="closed_form",
        guards=[sf.InputSetGuard(vehicle.input_set), sf.BarrierGuard()],
    )
    return Case("torch-vehicle/step", filt, filt.step, _sampler(vehicle), 3, 2)


def _learned_cases(rng: np.random.Generator) -> list[Case]:
    """The learned filter (``learning.filter_from_modules``: F_θ, π_θ, h_θ of
    ``learning.networks`` on the numpy adapters, the tracking law with ∂π_θ/∂x·F_θ, the
    input-set, barrier and look-ahead guards) on the vehicle's dimensions, random weights,
    in the closed form and the QP mode."""
    try:
        import torch

        from learning.learned_filter import filter_from_modules
        from learning.networks import BarrierNet, DynamicsNet, PolicyNet
    except ImportError:
        return []
    vehicle = sf.Vehicle()
    n, m = int(vehicle.state_dim), int(vehicle.input_dim)
    torch.manual_seed(int(rng.integers(1 << 31)))
    nets = (
        DynamicsNet(n, m, hidden=(32, 32), activation="tanh", angle_indices=(2,)),
        PolicyNet(n, m, hidden=(32, 32), angle_indices=(2,), saturation=0.45),
        BarrierNet(n, m, hidden=(32, 32), angle_indices=(2,)),
    )
    cases = []
    for mode in ("closed_form", "qp"):
        guards = [sf.InputSetGuard(vehicle.input_set), sf.BarrierGuard(), sf.LookaheadGuard()]
        filt = filter_from_modules(*nets, dt=0.1, gamma=1.0, mode=mode, guards=guards)
        cases.append(Case(f"learned-vehicle/{mode}/step", filt, filt.step, _sampler(vehicle), n, m))
    return cases


def build_cases(seed: int = 0, torch_case: bool = True) -> list[Case]:
    """Every fuzzed filter: each built-in system and the ACC, under ``step`` and
    ``filter``, in the QP mode (default back-end; osqp_direct) and the closed form,
    with and without guards; plus one torch barrier and the learned filter on our
    networks (``torch_case``)."""
    rng = np.random.default_rng(seed)
    solvers = [None] + (["osqp_direct"] if "osqp_direct" in available_solvers() else [])
    cases: list[Case] = []
    for name in (*SYSTEM_NAMES, "acc"):
        system, dynamics, barrier, policy = _system_parts(name)
        n, m = int(system.state_dim), int(system.input_dim)
        law = sf.TrackingLaw(policy, dynamics)
        dt = 0.02 if name == "acc" else 0.05
        guard_sets: list[list[Any]] = [
            [],
            [
                sf.InputSetGuard(system.input_set),
                sf.BarrierGuard(),
                sf.LookaheadGuard(margin=0.01),
            ],
        ]
        configs = [("qp", s) for s in solvers] + [("closed_form", None)]
        for mode, solver in configs:
            for guards in guard_sets:
                label = f"{name}/{mode}{'-' + solver if solver else ''}/{len(guards)}g"
                filt = sf.ICBFFilter(
                    dynamics, barrier, law, dt=dt, gamma=5.0, mode=mode, solver=solver,
                    guards=guards,
                )  # fmt: skip
                cases.append(Case(label + "/step", filt, filt.step, _sampler(system), n, m))
                held = sf.ICBFFilter(
                    dynamics, barrier, None, dt=dt, gamma=5.0, mode=mode, solver=solver,
                    guards=guards,
                )  # fmt: skip
                cases.append(Case(label + "/filter", held, held.filter, _sampler(system), n, m))
    if torch_case:
        extra = _torch_case(rng)
        if extra is not None:
            cases.append(extra)
        cases.extend(_learned_cases(rng))
    return cases


def spoil(value: np.ndarray, rng: np.random.Generator, rate: float) -> np.ndarray:
    """``value`` with each entry replaced by a ``SPECIAL_VALUES`` entry with
    probability ``rate``."""
    out = np.array(value, dtype=float)
    hit = rng.random(out.shape) < rate
    if hit.any():
        out[hit] = rng.choice(np.array(SPECIAL_VALUES), size=int(hit.sum()))
    return out


def fuzz_arguments(case: Case, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A fuzzed (x, u) for ``case``: a sample with special entries, a scaled-up
    sample, or (rarely) an argument of the wrong length."""
    x, u = case.sample(rng)
    roll = rng.random()
    if roll < 0.03:
        return (x, np.zeros(case.m + 1)) if rng.random() < 0.5 else (np.zeros(case.n + 1), u)
    if roll < 0.15:
        scale = 10.0 ** rng.uniform(-300, 300)
        return (x * scale, u) if rng.random() < 0.5 else (x, u * scale)
    rate = rng.choice([0.0, 0.1, 0.3, 1.0])
    return spoil(x, rng, rate), spoil(u, rng, rate)


def classify(case: Case, x: np.ndarray, u: np.ndarray) -> tuple[str, str]:
    """(outcome, detail) of one call ``case.call(x, u)``."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            u_next, result = case.call(x, u)
    except ProblemError as exc:
        return "problem_error", str(exc)[:120]
    except Exception as exc:  # noqa: BLE001 - counting what escapes is the point
        return "other_exception", f"{type(exc).__name__}: {exc}"[:200]
    finite = bool(np.all(np.isfinite(u_next)) and np.all(np.isfinite(result.v)))
    if not finite:
        return "non_finite", f"u_next={u_next} status={result.status} {result.solution.message}"
    flagged = result.fallback or bool(getattr(result, "flags", ()))
    if flagged and not result.solution.message:
        return "silent_fallback", f"status={result.status}"
    return ("fallback" if flagged else "ok"), ""


def run(steps: int, seed: int = 0, torch_case: bool = True, examples: int = 5) -> dict[str, Any]:
    """Fuzz ``steps`` calls spread over ``build_cases(seed)``; the counts per outcome,
    per case, and up to ``examples`` examples of each broken promise."""
    rng = np.random.default_rng(seed)
    cases = build_cases(seed, torch_case)
    counts: Counter[str] = Counter()
    per_case: dict[str, Counter[str]] = {c.name: Counter() for c in cases}
    found: dict[str, list[str]] = {k: [] for k in BROKEN}
    start = time.perf_counter()
    for _ in range(steps):
        case = cases[int(rng.integers(len(cases)))]
        if rng.random() < 0.02:
            case.filt.reset()
        x, u = fuzz_arguments(case, rng)
        outcome, detail = classify(case, x, u)
        counts[outcome] += 1
        per_case[case.name][outcome] += 1
        if outcome in found and len(found[outcome]) < examples:
            found[outcome].append(f"{case.name} x={x.tolist()} u={u.tolist()}: {detail}")
    return {
        "steps": steps,
        "seed": seed,
        "cases": len(cases),
        "seconds": round(time.perf_counter() - start, 2),
        "counts": dict(counts),
        "broken": sum(counts[k] for k in BROKEN),
        "examples": found,
        "per_case": {k: dict(v) for k, v in per_case.items()},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=50_000, help="fuzzed calls (default 50000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--no-torch", action="store_true", help="skip the torch barrier and the learned filter"
    )
    parser.add_argument("--out", type=Path, default=Path("out/fuzz/filter.json"))
    args = parser.parse_args(argv)
    from solvers.study.measure import silenced_c_stdout

    with silenced_c_stdout():  # OSQP prints its setup errors on bad data straight to fd 1
        report = run(args.steps, args.seed, torch_case=not args.no_torch)
    report["command"] = (
        f"python bench/filter_fuzz.py --steps {args.steps} --seed {args.seed}"
        + (" --no-torch" if args.no_torch else "")
        + f" --out {args.out}"
    )
    atomic_write_json(args.out, report)
    print(json.dumps({k: report[k] for k in ("steps", "seconds", "counts", "broken")}))
    return 1 if report["broken"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
