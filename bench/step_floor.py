"""Where a learned filter step's time goes, against the step budget of a 20× NMPC target.

Rolls the learned closed-form filter (``learning.filter_from_run``: neural h_θ,
F_θ, π_θ in numpy, with the guards) out from the vehicle benchmark's starts on the
true plant, then, on the recorded (x, u) sequence and in one process:

- times whole filter steps (µs per step);
- counts the network passes each step makes (values and value-and-Jacobian passes
  per network) and times each kind of pass alone on the same inputs, so
  ``network floor = Σ count × time`` is what one step costs in network arithmetic
  even with no other Python;
- with ``--c-probe``, compiles a plain C value pass (``cc -Ofast -march=native``,
  called through ctypes, in a temporary folder) and times it on the same weights and
  inputs: whether compiling the networks would buy the step budget back;
- with ``--benchmark DIR`` (a ``safefilter benchmark vehicle`` output), reads NMPC's
  controller time per trajectory and the learned closed form's mean steps per
  trajectory from its records and prints the per-step budget that a 20× faster
  controller time per trajectory would need: ``t_NMPC / (20 · steps)``.

Usage: ``python bench/step_floor.py RUN [--benchmark DIR] [--c-probe] [--starts 20]
[--repeats 5]``
(RUN: a vehicle run folder such as ``runs/vehicle-paper``). Prints a Markdown table.
Machines are shared and noisy: the shares and ratios are measured in one run.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import shutil
import subprocess
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

import learning
import learning.fast_inference as fi
import safefilter as sf


def _trajectory_inputs(filt: Any, system: Any, starts: np.ndarray) -> list[tuple]:
    """(x, u) at every step of the filter's closed loop from each start (true plant)."""
    pairs = []
    for x0 in starts:
        traj = sf.simulate(system, filt.step, x0, horizon=10.0, dt=0.1)
        # the filter is called with the state and the input that is applied now
        held = np.vstack([np.zeros((1, system.input_dim)), traj.inputs[:-1]])
        pairs += [(x, u) for x, u in zip(traj.states[:-1], held)]
    return pairs


def _time_steps(filt: Any, pairs: list[tuple], repeats: int) -> float:
    """Mean seconds per filter step over ``pairs`` (best of ``repeats`` sweeps)."""
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for x, u in pairs:
            filt.step(x, u)
        best = min(best, (time.perf_counter() - t0) / len(pairs))
    return best


def _count_passes(filt: Any, pairs: list[tuple]) -> tuple[Counter, dict]:
    """Passes per step by (network, kind), and one raw feature vector per network."""
    counts: Counter = Counter()
    inputs: dict = {}
    original = fi._MLP._forward

    def counted(self: Any, r: np.ndarray, derivs: Any) -> np.ndarray:
        key = (id(self), "value + Jacobian" if derivs is not None else "value")
        counts[key] += 1
        inputs.setdefault(id(self), (self, r.copy()))
        return original(self, r, derivs)

    fi._MLP._forward = counted  # type: ignore[method-assign]
    try:
        for x, u in pairs:
            filt.step(x, u)
    finally:
        fi._MLP._forward = original  # type: ignore[method-assign]
    per_step = Counter({k: v / len(pairs) for k, v in counts.items()})
    return per_step, inputs


def _seconds_per_call(fn: Any, *args: Any, calls: int = 5000) -> float:
    """Mean seconds of ``fn(*args)`` over ``calls`` calls, after 100 untimed ones."""
    for _ in range(100):
        fn(*args)
    t0 = time.perf_counter()
    for _ in range(calls):
        fn(*args)
    return (time.perf_counter() - t0) / calls


def _time_pass(mlp: Any, r: np.ndarray, kind: str) -> float:
    """Seconds per numpy pass of one network: ``"value"`` or ``"value + Jacobian"``."""
    return _seconds_per_call(mlp.value if kind == "value" else mlp.value_and_jacobian, r)


_C_PASS = r"""
#include <math.h>
/* y = W_L s(... s(W_1 x + b_1) ...) + b_L with s = tanh or relu; dims[0..L] */
void mlp_value(int L, const int *dims, const double *const *W, const double *const *b,
               int relu, const double *x, double *y, double *buf1, double *buf2) {
  const double *a = x;
  double *out = buf1;
  for (int l = 0; l < L; l++) {
    int n = dims[l], m = dims[l + 1];
    double *o = (l == L - 1) ? y : out;
    for (int i = 0; i < m; i++) {
      const double *row = W[l] + (long)i * n;
      double s = b[l][i];
      for (int j = 0; j < n; j++) s += row[j] * a[j];
      o[i] = (l == L - 1) ? s : (relu ? (s > 0.0 ? s : 0.0) : tanh(s));
    }
    a = o;
    out = (out == buf1) ? buf2 : buf1;
  }
}
"""


def _c_value_pass(mlp: Any, r: np.ndarray, folder: Path) -> tuple[float, float]:
    """(seconds per C value pass through ctypes, max |C − numpy|) for one network."""
    if mlp.activation not in ("tanh", "relu"):
        raise SystemExit(f"--c-probe supports tanh and relu networks, not {mlp.activation}")
    lib = folder / "mlp_value.so"
    if not lib.exists():
        (folder / "mlp_value.c").write_text(_C_PASS)
        cmd = ["cc", "-Ofast", "-march=native", "-shared", "-fPIC", "mlp_value.c", "-o", lib.name]
        subprocess.run(cmd + ["-lm"], cwd=folder, check=True)
    fn = ctypes.CDLL(str(lib)).mlp_value
    ptr = ctypes.POINTER(ctypes.c_double)
    weights = [np.ascontiguousarray(w) for w in mlp.weights]
    biases = [np.ascontiguousarray(b) for b in mlp.biases]
    n = len(weights)
    dims = [weights[0].shape[1]] + [w.shape[0] for w in weights]
    width = max(dims)
    y, buf1, buf2 = np.zeros(dims[-1]), np.zeros(width), np.zeros(width)
    r = np.ascontiguousarray(r, dtype=float)
    args = (
        n,
        (ctypes.c_int * (n + 1))(*dims),
        (ptr * n)(*[w.ctypes.data_as(ptr) for w in weights]),
        (ptr * n)(*[b.ctypes.data_as(ptr) for b in biases]),
        1 if mlp.activation == "relu" else 0,
        r.ctypes.data_as(ptr),
        y.ctypes.data_as(ptr),
        buf1.ctypes.data_as(ptr),
        buf2.ctypes.data_as(ptr),
    )
    fn(*args)
    error = float(np.max(np.abs(y - mlp.value(r))))
    return _seconds_per_call(fn, *args), error


def _budget(benchmark: Path) -> tuple[float, float]:
    """(NMPC's mean controller time per trajectory (s), learned-cf's mean steps) over
    the starts of the benchmark's report (``summary.json``)."""
    summary = json.loads((benchmark / "summary.json").read_text())
    starts = int(next(r["starts"] for r in summary if r["method"] == "nmpc"))

    def records(method: str) -> list[dict]:
        files = [benchmark / method / f"start_{i:04d}.json" for i in range(starts)]
        missing = [f for f in files if not f.exists()]
        if missing:
            raise SystemExit(f"{benchmark / method}: {len(missing)} of {starts} records missing")
        return [json.loads(f.read_text()) for f in files]

    t_nmpc = float(np.mean([r["controller_time"] for r in records("nmpc")]))
    steps = float(np.mean([r["steps"] for r in records("learned-cf")]))
    return t_nmpc, steps


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--benchmark", type=Path, default=None)
    ap.add_argument("--c-probe", action="store_true", help="time a compiled C value pass too")
    ap.add_argument("--starts", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    run = learning.load_run(args.run)
    filt = learning.filter_from_run(run)
    system = run.system
    starts = system.sample_initial_states(args.starts, np.random.default_rng([0, 0xBE7C]))
    pairs = _trajectory_inputs(filt, system, starts)
    step = _time_steps(filt, pairs, args.repeats)
    per_step, inputs = _count_passes(filt, pairs)
    names = {
        id(filt.dynamics.mlp): "F_θ",
        id(filt.barrier.mlp): "h_θ",
        id(filt.law.policy.mlp): "π_θ",
    }
    rows, floor = [], 0.0
    for (key, kind), count in sorted(per_step.items(), key=lambda kv: names.get(kv[0][0], "")):
        mlp, r = inputs[key]
        t = _time_pass(mlp, r, kind)
        floor += count * t
        rows.append(f"| {names.get(key, '?')} {kind} | {count:.2f} | {t * 1e6:.1f} |")
    print(f"{len(pairs)} steps from {args.starts} benchmark starts ({args.run})\n")
    print("| network pass | per step | µs per pass |\n|---|---|---|")
    print("\n".join(rows))
    print(
        f"\nfilter step: {step * 1e6:.0f} µs; network passes alone: {floor * 1e6:.0f} µs "
        f"({floor / step:.0%} of the step)"
    )
    if args.c_probe:
        if shutil.which("cc") is None:
            raise SystemExit("--c-probe needs a C compiler on PATH (cc)")
        with tempfile.TemporaryDirectory() as tmp:
            for key, (mlp, r) in inputs.items():
                t_c, err = _c_value_pass(mlp, r, Path(tmp))
                t_np = _time_pass(mlp, r, "value")
                print(
                    f"{names.get(key, '?')} value pass: C {t_c * 1e6:.1f} µs, numpy "
                    f"{t_np * 1e6:.1f} µs (max difference {err:.1e})"
                )
    if args.benchmark is not None and floor > 0.0:
        t_nmpc, steps = _budget(args.benchmark)
        budget = t_nmpc / (20.0 * steps)
        print(
            f"20× below NMPC's {t_nmpc * 1e3:.1f} ms per trajectory at the learned filter's "
            f"{steps:.1f} steps per trajectory ({args.benchmark}): {budget * 1e6:.0f} µs per "
            f"step, {budget / floor:.2f}× the network floor"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
