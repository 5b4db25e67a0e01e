"""How far float64 puts the learned integral law φ from its exact value, per implementation.

    python bench/phi_rounding.py runs/quadrotor_pendulum-paper [--points 10000] [--rows 8]

The learned law is ``φ(x, u) = (∂π_θ/∂x)(x)·F_θ(x, u) − K (u − π_θ(x))`` (docs/design.md
§1). On the states of ``bench/compiled_step.py`` (the system's initial-state sampler plus
N(0, 0.05²) noise, u uniform in 0.6 × U's box, seed 0) this takes the ``rows`` states
where the numpy step and the generated C step (``learning.export.compile_filter``, float64)
differ most in the next input, and evaluates φ there a fourth time in 50-digit arithmetic
(mpmath) from the same float64 weights: the networks' layers, their standardization,
the tangent of π_θ along F_θ and the radial saturation. It prints each implementation's
error against that value (numpy step, generated C, torch autograd), how far 20 random
1-ulp changes of x move the numpy step's next input (the function's own conditioning), and
the largest
standardized feature |(x − μ)/σ| of π_θ with its σ: a feature whose training data hardly
varied (σ ≪ its spread at the test states) makes the tangent F/σ large, and the layers
that cancel it lose that factor of float64's precision in every implementation.

[choice] Written out here, not with a library: the point is an independent evaluation of
the same function in another arithmetic, so it must not share code with any of the three.
Supports what the paper runs use: Linear, ReLU, Tanh and Softplus layers, angle features,
and no saturation or the radial (``soft_knee_saturation``) one; a priority saturation
stops with a message.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import mpmath as mp
import numpy as np
import torch
from compiled_step import sample_points  # bench/ is on sys.path when run as a script

from learning.checkpoints import load_run
from learning.export import c_compiler, compile_filter
from safefilter.experiments.methods import build

mp.mp.dps = 50


def _vector(a: Any) -> list[Any]:
    return [mp.mpf(float(v)) for v in np.ravel(np.asarray(a, dtype=np.float64))]


def _features(net: Any, x: list[Any], u: list[Any] | None, tx: list[Any] | None) -> Any:
    """Standardized features of (x[, u]) and, with ``tx``, their tangent along tx."""
    fe = net.features
    plain, angles = fe.plain.tolist(), list(fe.angle_indices)
    raw = [x[i] for i in plain] + [mp.cos(x[i]) for i in angles]
    raw += [mp.sin(x[i]) for i in angles] + (list(u) if u is not None else [])
    mean, std = _vector(fe.mean.double()), _vector(fe.std.double())
    out = [(r - m) / s for r, m, s in zip(raw, mean, std)]
    if tx is None:
        return out, None
    traw = [tx[i] for i in plain] + [-mp.sin(x[i]) * tx[i] for i in angles]
    traw += [mp.cos(x[i]) * tx[i] for i in angles]
    return out, [t / s for t, s in zip(traw, std)]


def _mlp(net: Any, z: list[Any], t: list[Any] | None) -> Any:
    for layer in net.mlp.net:
        if isinstance(layer, torch.nn.Linear):
            w = layer.weight.detach().double().numpy()
            b = _vector(layer.bias.detach())
            rows = [_vector(r) for r in w]
            z = [mp.fsum(wi * zi for wi, zi in zip(row, z)) + bi for row, bi in zip(rows, b)]
            if t is not None:
                t = [mp.fsum(wi * ti for wi, ti in zip(row, t)) for row in rows]
        elif isinstance(layer, torch.nn.ReLU):
            if t is not None:
                t = [ti if zi > 0 else mp.mpf(0) for ti, zi in zip(t, z)]
            z = [max(zi, mp.mpf(0)) for zi in z]
        elif isinstance(layer, torch.nn.Tanh):
            z = [mp.tanh(zi) for zi in z]
            if t is not None:
                t = [ti * (1 - zi * zi) for ti, zi in zip(t, z)]
        elif isinstance(layer, torch.nn.Softplus):
            beta, thr = mp.mpf(layer.beta), mp.mpf(layer.threshold)
            if t is not None:
                t = [
                    ti * (1 if beta * zi > thr else 1 / (1 + mp.exp(-beta * zi)))
                    for ti, zi in zip(t, z)
                ]
            z = [zi if beta * zi > thr else mp.log1p(mp.exp(beta * zi)) / beta for zi in z]
        else:
            raise SystemExit(f"no exact rule for layer {type(layer).__name__}")
    return z, t


def _saturation(policy: Any) -> Any:
    """The radial saturation ψ(s)/s as a function of s = √(‖z‖² + 1e-12)."""
    if policy.saturation is None:
        return None
    if policy.saturation_priority:
        raise SystemExit("a priority saturation has no exact rule here")
    r = mp.mpf(policy.saturation)
    a = mp.mpf(policy.saturation_knee) * r
    if a == 0:
        return lambda s: r * mp.tanh(s / r) / s
    return lambda s: (a + (r - a) * mp.tanh((s - a) / (r - a))) / s if s > a else mp.mpf(1)


def exact_phi(run: Any, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """φ(x, u) (m,) of the run's networks in 50-digit arithmetic, rounded to float64."""
    dyn, pol = run.dynamics, run.policy
    xs, us = _vector(x), _vector(u)
    fz, _ = _features(dyn, xs, us, None)
    y, _ = _mlp(dyn, fz, None)
    flow = [m + s * v for m, s, v in zip(_vector(dyn.out_mean), _vector(dyn.out_std), y)]
    pz, pt = _features(pol, xs, None, flow)
    y, t = _mlp(pol, pz, pt)
    z = [m + s * v for m, s, v in zip(_vector(pol.out_mean), _vector(pol.out_std), y)]
    tz = [s * v for s, v in zip(_vector(pol.out_std), t)]
    ratio = _saturation(pol)
    if ratio is None:
        pi, dpi = z, tz
    else:
        s = mp.sqrt(mp.fsum(v * v for v in z) + mp.mpf(1e-12))
        ds = mp.fsum(a * b for a, b in zip(z, tz)) / s
        g, dg = ratio(s), mp.diff(ratio, s)
        pi = [v * g for v in z]
        dpi = [tv * g + v * dg * ds for v, tv in zip(z, tz)]
    gain = mp.mpf(run.phi.gain)
    return np.array([float(d - gain * (ui - p)) for d, ui, p in zip(dpi, us, pi)])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="trained run folder (runs/SYSTEM-PRESET)")
    ap.add_argument("--points", type=int, default=10000)
    ap.add_argument("--rows", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if c_compiler() is None:
        raise SystemExit("no C compiler found: install cc or gcc, or set $CC")
    run = load_run(args.run)
    if getattr(run.phi, "simple", False):
        raise SystemExit("the run's law is φ = −K(u − π): no tangent to check")
    system, ref = build(
        "learned-cf-numpy",
        system_name=args.run.name.split("-")[0],
        obstacles=None,
        seed=0,
        run_dir=str(args.run),
        dt=0.1,
    )
    generated = compile_filter(ref)
    rng = np.random.default_rng(args.seed)
    xs, us = sample_points(system, args.points, rng)  # compiled_step.py's states, same seed
    gaps, results = np.empty(args.points), []
    for i, (x, u) in enumerate(zip(xs, us)):
        ref.reset()
        generated.reset()
        a, ra = ref.step(x, u)
        b, rb = generated.step(x, u)
        gaps[i] = float(np.max(np.abs(a - b)))
        results.append((ra, rb))
    order = np.argsort(-gaps)[: args.rows]
    pol = run.policy.double()
    law = run.phi.double()
    std = pol.features.std.double()
    print(f"{args.run}: {args.points} states, {int((gaps > 1e-12).sum())} with |Δu_next| > 1e-12")
    print(
        "| state | guarded | numpy vs C, max abs Δu_next | φ error vs exact: numpy | generated C "
        "| torch | max |φ| | largest |(x − μ)/σ| of π_θ | its σ | 1-ulp change of x: max Δu_next |"
    )
    print("|---:|:---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for i in order:
        ra, rb = results[i]
        xt, ut = torch.tensor(xs[i][None]), torch.tensor(us[i][None])
        with torch.no_grad():
            feat = pol.features(xt)[0]
        phi_torch = law(xt, ut).detach().numpy()[0]
        exact = exact_phi(run, xs[i], us[i])
        errs = [float(np.max(np.abs(v - exact))) for v in (ra.phi, rb.phi, phi_torch)]
        k = int(feat.abs().argmax())
        ulp = 0.0  # the numpy step's sensitivity: 20 random 1-ulp changes of x
        for _ in range(20):
            ref.reset()
            xp = xs[i] * (1.0 + np.finfo(float).eps * rng.choice([-1.0, 1.0], xs[i].shape))
            ulp = max(ulp, float(np.max(np.abs(ref.step(xp, us[i])[0] - ra.u_next))))
        print(
            f"| {i} | {'yes' if ra.guarded else 'no'} | {gaps[i]:.2e} | {errs[0]:.2e} | "
            f"{errs[1]:.2e} | {errs[2]:.2e} | {np.abs(exact).max():.2f} | "
            f"{float(feat[k].abs()):.1f} | {float(std[k]):.1e} | {ulp:.1e} |"
        )
    small = (std < 1e-3).nonzero().flatten().tolist()
    print(f"π_θ features with σ < 1e-3: {small} (σ = {[f'{float(std[j]):.1e}' for j in small]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
