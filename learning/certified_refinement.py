"""Counterexample-guided training of h_θ toward a certificate (docs/design.md §7.3).

Each round, with ``certify`` a certifier of a barrier (``verification.certify_icbf``
with F_θ, φ, the box and the budget fixed, passed in by the caller)::

    cert = certify(h_θ)
    pool += cert.counterexamples ∪ centres of undecided cells (at most ``pool_per_round``),
            labelled by the ground truth (safe iff x ∈ S_x and u ∈ U)
    fine-tune a copy of h_θ on batches mixing the pool with D_h (``finetune_barrier``)
    accuracy = sign accuracy of h_θ on the held-out D_h_test

The round kept is the one with the largest certified fraction among those whose
held-out sign accuracy is at least ``min_accuracy`` (round 0, the barrier given,
when none is). The barrier given is never modified.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from solvers.exceptions import ProblemError

from .counterexamples import finetune_barrier
from .training import sign_accuracy

__all__ = ["CertifiedRefinement", "certified_refinement"]


@dataclass
class CertifiedRefinement:
    """The kept barrier and its certificate, and one record per round."""

    barrier: Any
    certificate: Any
    best_round: int
    history: list[dict[str, Any]] = field(default_factory=list)


def certified_refinement(
    barrier: torch.nn.Module,
    dynamics: Any,
    phi: Any,
    certify: Callable[[Any], Any],
    labels: Callable[[Any, Any], Any],
    data: tuple[np.ndarray, np.ndarray, np.ndarray],
    test_data: tuple[np.ndarray, np.ndarray, np.ndarray],
    *,
    rounds: int,
    min_accuracy: float | None = None,
    pool_per_round: int = 4096,
    steps: int = 300,
    gamma: Any = 1.0,
    v_max: float = 1.0,
    eps: float = 0.01,
    weights: tuple[float, float, float] = (1.0, 1.0, 1.0),
    seed: int = 0,
    log: Callable[[str], None] | None = None,
    initial: Any = None,
) -> CertifiedRefinement:
    """Fine-tune a copy of h_θ on certificate counterexamples and undecided cells.

    Parameters
    ----------
    barrier, dynamics, phi : torch modules (F and φ stay fixed)
    certify : callable h -> Certificate
    labels : callable (x, u) -> bool array, the ground truth
    data, test_data : (x (N,n), u (N,m), safe (N,))
        D_h (training) and D_h_test (held out).
    rounds : int
        Fine-tuning rounds (≥ 0).
    min_accuracy : float, optional
        The held-out sign accuracy a kept round needs (default: round 0's).
    initial : Certificate, optional
        The barrier's certificate when the caller has it already (round 0).
    """
    if rounds < 0:
        raise ProblemError(f"rounds must be >= 0, got {rounds}")
    h = copy.deepcopy(barrier)
    n = data[0].shape[1]
    rng = np.random.default_rng(seed)
    cert = certify(h) if initial is None else initial
    acc0 = sign_accuracy(h, *test_data)
    need = acc0 if min_accuracy is None else float(min_accuracy)
    history = [_record(0, cert, acc0, 0)]
    best = (cert.certified_fraction, 0, copy.deepcopy(h), cert)
    say = log or (lambda _s: None)
    say(f"round 0: {cert.verdict()}; held-out sign accuracy {acc0:.4f}")
    pool_x = np.zeros((0, n))
    pool_u = np.zeros((0, data[1].shape[1]))
    pool_s = np.zeros(0, dtype=bool)
    for r in range(1, rounds + 1):
        pts = [np.asarray(cert.counterexamples, dtype=float)]
        und = cert.cells[cert.status == "undecided"]
        if len(und):
            centres = (und[:, 0] + und[:, 1]) / 2
            pts.append(centres[rng.permutation(len(centres))[:pool_per_round]])
        z = np.concatenate(pts) if pts else np.zeros((0, n))
        z = z[: pool_per_round * 2]
        if len(z) == 0:
            say(f"round {r}: nothing left to learn from")
            break
        s = np.asarray(labels(torch.as_tensor(z[:, :n]), torch.as_tensor(z[:, n:])), dtype=bool)
        pool_x = np.concatenate([pool_x, z[:, :n]])
        pool_u = np.concatenate([pool_u, z[:, n:]])
        pool_s = np.concatenate([pool_s, s])
        finetune_barrier(
            h,
            dynamics,
            phi,
            data,
            (pool_x, pool_u, pool_s),
            gamma=gamma,
            eps=eps,
            v_max=v_max,
            weights=weights,
            steps=steps,
            seed=seed + r,
        )
        cert = certify(h)
        acc = sign_accuracy(h, *test_data)
        history.append(_record(r, cert, acc, len(z)))
        say(f"round {r}: {cert.verdict()}; held-out sign accuracy {acc:.4f}")
        if acc >= need and cert.certified_fraction > best[0]:
            best = (cert.certified_fraction, r, copy.deepcopy(h), cert)
    return CertifiedRefinement(
        barrier=best[2], certificate=best[3], best_round=best[1], history=history
    )


def _record(r: int, cert: Any, accuracy: float, added: int) -> dict[str, Any]:
    return {
        "round": r,
        "certified": cert.certified_fraction,
        "falsified": cert.falsified_fraction,
        "undecided": cert.undecided_fraction,
        "counterexamples": int(len(cert.counterexamples)),
        "held_out_sign_accuracy": accuracy,
        "points_added": added,
    }
