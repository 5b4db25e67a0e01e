"""How far a learned run's ICBF is from certifiable: its margin, and how much q moves in a cell.

::

    python bench/certifiability.py RUN_DIR [--points 20000] [--cells 64] [--samples 400]

Prints, for the run's h_θ, F_θ and learned φ over the verifier's padded box:

- quantiles of the bounded-condition margin ``v_max‖p‖ − q`` at uniform points of S;
- for cells 1/64, 1/256 and 1/1024 of the box wide in every dimension, centred at
  uniform points, the median sampled range of q and φ in a cell, and the median
  width of their certified enclosures (``verification.bounds.bound_icbf``).

A cell is certifiable only where the margin exceeds q's range in it; the ratio of
the enclosure's width to the sampled range is what the bounds lose.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from learning.checkpoints import load_run  # noqa: E402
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
    args = ap.parse_args()
    torch.set_num_threads(1)
    run = load_run(args.run_dir)
    h, F, pi = float64_copy(run.barrier), float64_copy(run.dynamics), float64_copy(run.policy)
    phi = LearnedPhi(pi, F, run.gain)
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
    print(f"{args.run_dir}: {int(in_s.sum())} of {args.points} points in S")
    print(
        "margin v_max||p|| - q on S: 0.1% {:.4f}, 1% {:.4f}, 5% {:.4f}, median {:.4f}".format(*qs)
    )
    print(f"violations on S: {int(((margin < 0) & in_s).sum())}")
    k = args.samples
    for div in (64, 256, 1024):
        c = z[: args.cells]
        w = (hi - lo) / div
        boxes = torch.stack([c - w / 2, c + w / 2], 1)
        b = bound_icbf(h, F, phi, boxes, n, gamma=run.gamma)
        r = torch.rand(args.cells, k, d, generator=g, dtype=torch.float64)
        pts = (boxes[:, 0][:, None] + r * (boxes[:, 1] - boxes[:, 0])[:, None]).reshape(-1, d)
        _, _, q = icbf_pq_torch(h, F, phi, pts[:, :n], pts[:, n:], run.gamma)
        with torch.no_grad():
            ph = phi(pts[:, :n], pts[:, n:]).reshape(args.cells, k, -1)
        q = q.reshape(args.cells, k)
        q_range = float((q.amax(1) - q.amin(1)).median())
        phi_range = float((ph.amax(1) - ph.amin(1)).amax(-1).median())
        q_width = float((b.q[1] - b.q[0]).median())
        phi_width = float((b.phi[1] - b.phi[0]).amax(-1).median())
        print(
            f"cells 1/{div}: q range {q_range:.4g} (enclosure {q_width:.4g}, "
            f"{q_width / q_range:.1f}x), phi range {phi_range:.4g} (enclosure {phi_width:.4g})"
        )


if __name__ == "__main__":
    main()
