"""How far a learned run's ICBF is from certifiable: its margin, how much q moves in a
cell, and how much of that the certified enclosures add.

::

    python bench/certifiability.py RUN_DIR [--points 20000] [--cells 64] [--samples 400]
                                           [--depths 0,16] [--simple-law] [--cap C]

Prints, for the run's h_θ, F_θ and learned φ over the verifier's padded box:

- quantiles of the bounded-condition margin ``v_max‖p‖ − q`` and of h at uniform points
  of S;
- for cells 1/16 … 1/1024 of the box wide in every dimension, centred at uniform points
  of S: the median sampled range of h, F (its widest component) and q in a cell, and for
  each back-substitution depth (``verification.bounds.backsub``; 0: forward affine
  bounds only) the median width of their certified enclosures
  (``verification.bounds.bound_icbf``), the fraction of the cells on which the bounded
  condition is proven, and the time per cell.

With ``--cap C`` the barrier is min(h_θ, C) (``learning.networks.capped_barrier``): it
also prints the fraction of S where h_θ < C, and the cells start at 1/8; F's enclosure
is the median over the cells it was bounded on (not those where h sits at the cap).

A cell is certifiable only where the margin exceeds q's range in it; the ratio of
the enclosure's width to the sampled range is what the bounds lose.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from learning.checkpoints import load_run  # noqa: E402
from learning.networks import capped_barrier  # noqa: E402
from learning.phi import LearnedPhi  # noqa: E402
from safefilter.torch_models import icbf_pq_torch  # noqa: E402
from verification import point_margin  # noqa: E402
from verification.bounds import bound_icbf, float64_copy  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--points", type=int, default=20000)
    ap.add_argument("--cells", type=int, default=64)
    ap.add_argument("--samples", type=int, default=400)
    ap.add_argument("--v-max", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--depths", default="0,16", help="back-substitution depths compared")
    ap.add_argument("--simple-law", action="store_true", help="phi = -K (u - pi(x))")
    ap.add_argument("--cap", type=float, help="bound h = min(h_θ, CAP) instead of h_θ")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    run = load_run(args.run_dir)
    barrier = run.barrier if args.cap is None else capped_barrier(run.barrier, args.cap)
    h, F, pi = float64_copy(barrier), float64_copy(run.dynamics), float64_copy(run.policy)
    phi = LearnedPhi(pi, F, run.gain, simple=args.simple_law)
    xb = run.system.state_box().padded(0.1)
    ub = run.system.input_set.bounding_box().padded(0.2)
    lo = torch.tensor(np.r_[xb.lo, ub.lo])
    hi = torch.tensor(np.r_[xb.hi, ub.hi])
    n, d = len(xb.lo), len(lo)
    g = torch.Generator().manual_seed(args.seed)
    z = lo + (hi - lo) * torch.rand(args.points, d, generator=g, dtype=torch.float64)
    hv, margin = point_margin(h, F, phi, z, n, run.gamma, args.v_max, 0.0)
    in_s = hv >= 0
    qs = np.quantile(margin[in_s].numpy(), [0.001, 0.01, 0.05, 0.5])
    law = "phi = -K(u - pi)" if args.simple_law else "phi = dpi/dx F - K(u - pi)"
    print(f"{args.run_dir} ({law}): {int(in_s.sum())} of {args.points} points in S")
    print(
        "margin v_max||p|| - q on S: 0.1% {:.4f}, 1% {:.4f}, 5% {:.4f}, median {:.4f}".format(*qs)
    )
    hq = np.quantile(hv[in_s].detach().numpy(), [0.01, 0.5, 0.99])
    print("h on S: 1% {:.4f}, median {:.4f}, 99% {:.4f}".format(*hq))
    print(f"violations on S: {int(((margin < 0) & in_s).sum())}")
    if args.cap is not None:
        below = float((hv[in_s] < args.cap).double().mean())
        print(f"fraction of S where h_θ < cap {args.cap:g}: {below:.4f}")
    depths = [int(v) for v in args.depths.split(",")]
    k = args.samples
    c = z[in_s][: args.cells]
    print("| cell | sampled h / F / q range | depth | enclosure h / F / q | proven | ms a cell |")
    print("|---|---|---:|---|---:|---:|")
    for div in (16, 32, 64, 256, 1024) if args.cap is None else (8, 16, 32, 64, 256):
        w = (hi - lo) / div
        boxes = torch.stack([c - w / 2, c + w / 2], 1)
        r = torch.rand(len(c), k, d, generator=g, dtype=torch.float64)
        pts = (boxes[:, 0][:, None] + r * (boxes[:, 1] - boxes[:, 0])[:, None]).reshape(-1, d)
        hs, _, q = icbf_pq_torch(h, F, phi, pts[:, :n], pts[:, n:], run.gamma)
        with torch.no_grad():
            fs = F(pts[:, :n], pts[:, n:]).reshape(len(c), k, -1)
        q, hs = q.reshape(len(c), k), hs.detach().reshape(len(c), k)
        ranges = [
            float((hs.amax(1) - hs.amin(1)).median()),
            float((fs.amax(1) - fs.amin(1)).amax(-1).median()),
            float((q.amax(1) - q.amin(1)).median()),
        ]
        for depth in depths:
            t0 = time.perf_counter()
            b = bound_icbf(h, F, phi, boxes, n, gamma=run.gamma, back_substitution=depth)
            ms = (time.perf_counter() - t0) / len(c) * 1e3
            widths = [
                float((b.h[1] - b.h[0]).median()),
                float((b.F[1] - b.F[0]).amax(-1).nan_to_num(posinf=float("nan")).nanmedian()),
                float((b.q[1] - b.q[0]).median()),
            ]
            proven = float((b.q[1] <= args.v_max * b.p_norm_min).double().mean())
            print(
                f"| 1/{div} | {' / '.join(f'{v:.3g}' for v in ranges)} | {depth} | "
                f"{' / '.join(f'{v:.3g}' for v in widths)} | {proven:.3f} | {ms:.1f} |"
            )


if __name__ == "__main__":
    main()
