"""The compiled learned step against the numpy step, side by side: the C generated from
the CasADi step (learning.export.compile_filter) in float64 and float32: how far each
moves the next input, and how long a step takes.

    python bench/compiled_step.py runs/vehicle-paper [--points 2000] [--seed 0]
        [--batch 100000] [--march x86-64-v3] [--casadi-helpers]

States: the system's own initial-state sampler plus N(0, 0.05²) noise; inputs uniform in
the input set's bounding box, scaled by 0.6. For each point the closed-form learned filter
(``learned-cf``'s guards) steps once in numpy, compiled float64 and compiled float32; the
table gives the largest |Δu_next| against numpy, the steps whose guard decision differs,
and the mean time per step of each (one process, interleaved, after a warm-up pass).
``--batch N`` also times ``safefilter.batch.step_batch`` on the generated step over N
such states (every row from a reset filter; all cores) and checks 1,000 of its rows
against single numpy steps. ``--march ARCH`` builds the generated code for ARCH
(e.g. ``x86-64-v3``: AVX2 and FMA, no AVX-512) instead of ``-march=native``.
``--casadi-helpers`` adds the two steps built with CasADi's own runtime helpers (libm's
fmax/fmin, helpers exported and so called through the PLT; the matrix product rewritten
as in both), interleaved with the others, and times each compiled step's C call alone
over the states (warm caches). The CPU model and its vector extensions head
the output.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from learning.export import c_compiler, compile_filter
from learning.export.step import NO_HINT
from safefilter.batch import step_batch
from safefilter.experiments.methods import build

VECTOR_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512vl")


def cpu_description() -> str:
    """The CPU model, core count and vector extensions, from /proc/cpuinfo."""
    model, flags = "unknown CPU", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and model == "unknown CPU":
                model = value.strip()
            elif key.strip() == "flags" and not flags:
                flags = set(value.split())
    except OSError:
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    isa = " ".join(f for f in VECTOR_FLAGS if f in flags) or "none listed"
    return f"{model}, {cores} cores, vector ISA: {isa}"


def sample_points(
    system: Any, points: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The protocol's states and inputs: the system's initial-state sampler plus N(0, 0.05²)
    noise, (points, n); u uniform in 0.6 × the input ball's bounding box, (points, m)."""
    x0 = system.sample_initial_states(points, rng)
    xs = x0 + 0.05 * rng.standard_normal(x0.shape)
    radius = float(system.input_set.radius)
    us = np.asarray(system.input_set.center) + 0.6 * radius * rng.uniform(
        -1.0, 1.0, (points, system.input_dim)
    )
    return xs, us


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="trained run folder (runs/SYSTEM-PRESET)")
    ap.add_argument("--points", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch", type=int, default=0, help="states of the batched timing (0: none)")
    ap.add_argument("--march", default="native", help="-march of the generated code's build")
    ap.add_argument(
        "--casadi-helpers",
        action="store_true",
        help="also time the step built with CasADi's own fmax/fmin and exported helpers",
    )
    args = ap.parse_args(argv)
    if args.march != "native":
        import learning.export.compiled as compiled

        compiled.CFLAGS = tuple(
            f"-march={args.march}" if f.startswith("-march=") else f for f in compiled.CFLAGS
        )
    if c_compiler() is None:
        raise SystemExit("no C compiler found: install cc or gcc, or set $CC")
    system_name = args.run.name.split("-")[0]
    system, ref = build(
        "learned-cf-numpy",
        system_name=system_name,
        obstacles=None,
        seed=0,
        run_dir=str(args.run),
        dt=0.1,
    )
    generated = compile_filter(ref)
    generated32 = compile_filter(ref, precision="float32")
    steps = {
        "numpy": ref.step,
        "generated float64": generated.step,
        "generated float32": generated32.step,
    }
    if args.casadi_helpers:
        for precision in ("float64", "float32"):
            steps[f"generated {precision}, CasADi's helpers"] = _with_casadi_helpers(
                ref, precision
            ).step
    rng = np.random.default_rng(args.seed)
    xs, us = sample_points(system, args.points, rng)
    for step in steps.values():  # warm-up
        step(xs[0], us[0])
    times = {k: 0.0 for k in steps}
    worst = {k: 0.0 for k in steps if k != "numpy"}
    flips = {k: 0 for k in worst}
    statuses = {k: 0 for k in worst}
    guarded = 0
    for x, u in zip(xs, us):
        out = {}
        for name, step in steps.items():
            t0 = time.perf_counter()
            out[name] = step(x, u)
            times[name] += time.perf_counter() - t0
        base, base_res = out["numpy"]
        guarded += base_res.guarded
        for name in worst:
            u_next, res = out[name]
            worst[name] = max(worst[name], float(np.max(np.abs(u_next - base))))
            flips[name] += res.guarded != base_res.guarded
            statuses[name] += res.status != base_res.status
    print(cpu_description())
    radius = float(system.input_set.radius)
    print(f"{args.run}: {args.points} points, input radius {radius}, {guarded} numpy steps guarded")
    print(
        "| step | max abs du_next vs numpy | guard decisions differing | statuses differing "
        "| mean step (us) |"
    )
    print("|---|---:|---:|---:|---:|")
    for name in steps:
        dev = "-" if name == "numpy" else f"{worst[name]:.2e}"
        flip = "-" if name == "numpy" else str(flips[name])
        status = "-" if name == "numpy" else str(statuses[name])
        mean = times[name] / args.points * 1e6
        print(f"| {name} | {dev} | {flip} | {status} | {mean:.1f} |")
    if args.casadi_helpers:
        _c_call_alone(steps, xs, us)
    if args.batch:
        for compiled in (generated, generated32):
            _batch(system, ref, compiled, args.batch, rng)
    return 0


def _c_call_alone(steps: dict, xs: np.ndarray, us: np.ndarray) -> None:
    """Each compiled step's C call alone over the states (warm caches): µs per call, the
    least of five rounds."""
    compiled = {name: step.__self__ for name, step in steps.items() if name != "numpy"}
    best = dict.fromkeys(compiled, np.inf)
    for _ in range(5):  # rounds, the steps taking turns
        for name, c in compiled.items():
            c._arg_hints[:] = NO_HINT  # every call from a reset filter
            t0 = time.perf_counter()
            for x, u in zip(xs, us):
                c._x[:], c._u[:] = x, u
                c._step.run()
            best[name] = min(best[name], (time.perf_counter() - t0) / len(xs) * 1e6)
    print("| compiled step | C call alone, reset filter, least of 5 rounds (us) |")
    print("|---|---:|")
    for name, value in best.items():
        print(f"| {name} | {value:.1f} |")


def _with_casadi_helpers(ref: object, precision: str) -> object:
    """The generated step built with CasADi's own fmax, fmin and exported helpers (only
    the matrix product rewritten), for comparison with ``learning.export.codegen``'s."""
    import learning.export.compiled as compiled
    from learning.export.codegen import MTIMES_SIGNATURE, replace_helper

    rewrite = compiled.contiguous_products
    compiled.contiguous_products = lambda source: replace_helper(source, MTIMES_SIGNATURE)
    try:
        return compile_filter(ref, precision=precision)  # type: ignore[arg-type]
    finally:
        compiled.contiguous_products = rewrite


def _batch(system: object, ref: object, generated: object, count: int, rng: object) -> None:
    """Steps per second of ``step_batch`` on the generated step, and a check of its rows."""
    x0 = system.sample_initial_states(count, rng)  # type: ignore[attr-defined]
    X = x0 + 0.05 * rng.standard_normal(x0.shape)  # type: ignore[attr-defined]
    U = np.asarray(system.input_set.center) + 0.6 * float(  # type: ignore[attr-defined]
        system.input_set.radius  # type: ignore[attr-defined]
    ) * rng.uniform(-1.0, 1.0, (count, system.input_dim))  # type: ignore[attr-defined]
    generated.reset()  # type: ignore[attr-defined]
    step_batch(generated, X[:1024], U[:1024])  # warm-up
    t0 = time.perf_counter()
    result = step_batch(generated, X, U)
    elapsed = time.perf_counter() - t0
    worst = 0.0
    for i in range(0, count, max(1, count // 1000)):
        ref.reset()  # type: ignore[attr-defined]
        u_next, _ = ref.step(X[i], U[i])  # type: ignore[attr-defined]
        worst = max(worst, float(np.max(np.abs(u_next - result.u_next[i]))))
    ref.reset()  # type: ignore[attr-defined]
    print(
        f"step_batch, generated {generated.precision}, {count} states, "  # type: ignore[attr-defined]
        f"{os.cpu_count()} threads: "
        f"{count / elapsed:.0f} steps/s ({elapsed:.2f} s); guarded {int(result.guarded.sum())}; "
        f"max |du_next| vs numpy on 1000 rows {worst:.2e}"
    )


if __name__ == "__main__":
    sys.exit(main())
