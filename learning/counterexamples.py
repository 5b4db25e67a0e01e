"""Counterexample-guided refinement of a learned barrier h_θ (docs/design.md §7).

The loop, with ``verify`` a verifier of a barrier (e.g. ``verification.verify_icbf``
with fixed F, φ, box, settings and labels)::

    report = verify(h_θ)                              # grid or Sobol sample of X × U
    while report.violations[target] > 0 for some target and round < rounds:
        pool += worst violating points (+ jittered copies within a cell), labelled
                by the ground-truth labels (safe iff x ∈ S_x and u ∈ U)
        fine-tune h_θ with learning.losses.barrier_loss on batches mixing the pool
                with the original labelled data D_h
        report = verify(h_θ)

F_θ and φ stay fixed (they are evaluated once per round on the training points).
The barrier passed in is never modified: a deep copy is refined and returned.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from solvers.exceptions import ProblemError

from .losses import barrier_loss

__all__ = ["RefinementResult", "finetune_barrier", "counterexample_loop"]


@dataclass
class RefinementResult:
    """Outcome of ``counterexample_loop``.

    Attributes
    ----------
    barrier : torch module
        The refined copy of h_θ (the best round's with ``keep_best``).
    reports : list of VerificationReport
        The report before any fine-tuning, then one after each round.
    history : list of dict
        Per round: violations and rates per check, counterexamples added, pool size,
        the last fine-tuning loss parts.
    converged : bool
        True when every target check has 0 violations in ``final``.
    best_round : int
        The round whose barrier is returned.
    targets : tuple of str
    """

    barrier: Any
    reports: list[Any]
    history: list[dict[str, Any]] = field(default_factory=list)
    converged: bool = False
    targets: tuple[str, ...] = ("icbf_condition",)
    best_round: int = 0

    @property
    def final(self) -> Any:
        """The report of the returned barrier (the best round's with ``keep_best``)."""
        return self.reports[self.best_round]

    def residual(self) -> dict[str, int]:
        """Violations of every target check in ``final``."""
        return {t: int(self.final.violations[t]) for t in self.targets}


def _score(report: Any, targets: tuple[str, ...]) -> tuple[int, int]:
    """Order of preference: fewer target violations, then fewer label disagreements."""
    return (
        sum(int(report.violations[t]) for t in targets),
        int(report.violations.get("label_agreement", 0)),
    )


def _evaluate_fixed(
    F: Any, phi: Any, x: torch.Tensor, u: torch.Tensor, chunk: int = 16384
) -> tuple[torch.Tensor, torch.Tensor]:
    fs, ps = [], []
    for i in range(0, len(x), chunk):
        xb, ub = x[i : i + chunk], u[i : i + chunk]
        with torch.no_grad():
            fs.append(F(xb, ub).detach())
        ps.append(phi(xb, ub).detach())
    return torch.cat(fs), torch.cat(ps)


def finetune_barrier(
    barrier: torch.nn.Module,
    F: Any,
    phi: Any,
    data: tuple[np.ndarray, np.ndarray, np.ndarray],
    pool: tuple[np.ndarray, np.ndarray, np.ndarray],
    *,
    gamma: Any = 1.0,
    eps: float = 0.01,
    v_max: float = 1.0,
    weights: tuple[float, float, float] = (1.0, 1.0, 1.0),
    steps: int = 300,
    lr: float = 5e-4,
    batch_size: int = 512,
    pool_fraction: float = 0.5,
    seed: int = 0,
) -> dict[str, float]:
    """Fine-tune ``barrier`` in place with ``barrier_loss`` on batches of data ∪ pool.

    Parameters
    ----------
    barrier : torch module h(x (N,n), u (N,m)) -> (N,)
    F, phi : fixed dynamics and integral law (evaluated once, not trained)
    data : (x (N,n), u (N,m), safe bool (N,))
        The original labelled data (D_h).
    pool : (x (K,n), u (K,m), safe bool (K,))
        Counterexamples with their ground-truth labels.
    gamma, eps, v_max, weights
        As in ``learning.losses.barrier_loss`` (use the values h_θ was trained with).
    steps, lr, batch_size
        Adam steps, learning rate, points per batch.
    pool_fraction : float
        Share of every batch drawn from the pool (in (0, 1)).

    Returns
    -------
    dict
        The loss parts of the last step.
    """
    if not 0.0 < pool_fraction < 1.0:
        raise ProblemError(f"pool_fraction must be in (0, 1), got {pool_fraction}")
    if steps < 1 or batch_size < 2:
        raise ProblemError(f"steps must be >= 1 and batch_size >= 2, got {steps}, {batch_size}")
    dtype = next(barrier.parameters()).dtype
    tensors = []
    for name, (x, u, s) in (("data", data), ("pool", pool)):
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        s = np.asarray(s, dtype=bool)
        if x.ndim != 2 or u.ndim != 2 or len(x) != len(u) or s.shape != (len(x),):
            raise ProblemError(
                f"{name} must be (x (N,n), u (N,m), safe (N,)), got {x.shape}, {u.shape}, {s.shape}"
            )
        xt = torch.as_tensor(x, dtype=dtype)
        ut = torch.as_tensor(u, dtype=dtype)
        f, p = _evaluate_fixed(F, phi, xt, ut) if len(xt) else (xt, ut)
        tensors.append((xt, ut, torch.as_tensor(s), f, p))
    (xd, ud, sd, fd, pd), (xp, up, sp, fp, pp) = tensors
    if len(xd) == 0:
        raise ProblemError("data must hold at least one labelled sample")
    gen = torch.Generator().manual_seed(int(seed))
    barrier.train()
    barrier.requires_grad_(True)
    opt = torch.optim.Adam(barrier.parameters(), lr=lr)
    k_pool = int(round(batch_size * pool_fraction)) if len(xp) else 0
    k_data = batch_size - k_pool
    parts: dict[str, float] = {}
    for _ in range(int(steps)):
        i = torch.randint(len(xd), (k_data,), generator=gen)
        xs, us, ss, fs, ps = [xd[i]], [ud[i]], [sd[i]], [fd[i]], [pd[i]]
        if k_pool:
            j = torch.randint(len(xp), (k_pool,), generator=gen)
            xs.append(xp[j])
            us.append(up[j])
            ss.append(sp[j])
            fs.append(fp[j])
            ps.append(pp[j])
        fb, pb = torch.cat(fs), torch.cat(ps)
        loss, parts = barrier_loss(
            barrier,
            torch.cat(xs),
            torch.cat(us),
            torch.cat(ss),
            lambda *_: fb,
            lambda *_: pb,  # fb, pb are bound per step  # noqa: B023
            gamma=gamma,
            eps=eps,
            v_max=v_max,
            weights=weights,
        )
        opt.zero_grad()
        loss.backward()
        opt.step()
    barrier.eval()
    barrier.requires_grad_(False)
    return parts


def counterexample_loop(
    barrier: torch.nn.Module,
    F: Any,
    phi: Any,
    x_box: Any,
    u_box: Any,
    labels: Callable[[torch.Tensor, torch.Tensor], Any],
    data: tuple[np.ndarray, np.ndarray, np.ndarray],
    *,
    gamma: Any = 1.0,
    v_max: float = 1.0,
    rounds: int = 5,
    targets: Sequence[str] = ("icbf_condition", "bounded_icbf_condition"),
    sources: Sequence[str] = ("icbf_condition", "bounded_icbf_condition", "label_agreement"),
    jitter_copies: int = 4,
    eps: float = 0.01,
    weights: tuple[float, float, float] = (1.0, 1.0, 1.0),
    steps: int = 300,
    lr: float = 5e-4,
    batch_size: int = 512,
    pool_fraction: float = 0.5,
    seed: int = 0,
    progress: bool = False,
    keep_best: bool = True,
    verifier: Callable[[torch.nn.Module], Any],
) -> RefinementResult:
    """Verify → add counterexamples → fine-tune → verify, until the targets hold or ``rounds``.

    Parameters
    ----------
    barrier, F, phi : torch modules / functions as for ``verify_icbf``
    x_box, u_box : the verified box
    labels : callable x, u -> bool (N,)
        Ground-truth labels (safe iff x ∈ S_x and u ∈ U); also used by the verifier.
    data : (x, u, safe)
        The original labelled data, mixed into every batch.
    rounds : int
        At most this many fine-tuning rounds (≥ 0).
    targets : check names
        The loop stops when every one has 0 violations on the verifier's points.
    sources : check names
        Whose kept counterexamples join the pool.
    jitter_copies : int
        Extra copies of each counterexample, uniform within ± half a grid cell
        (or ±1 % of the box for samples).
    keep_best : bool
        Return the barrier of the best round (fewest target violations, then fewest
        label disagreements; round 0 is the input) instead of the last one, so the
        loop never hands back a barrier worse than it was given.
    verifier : callable h -> report
        Verifies a barrier, e.g. ``lambda h: verification.verify_icbf(h, F, phi, x_box,
        u_box, settings=settings, safe=labels)`` with ``settings`` a
        ``verification.VerifySettings`` holding the same γ and v_max (and a grid
        resolution, so that counterexamples are jittered within a cell). Injected,
        because ``learning`` does not import ``verification`` (imports flow one way; the
        composition root, ``safefilter verify``, wires the two).
    """
    if rounds < 0:
        raise ProblemError(f"rounds must be >= 0, got {rounds}")
    h = copy.deepcopy(barrier)
    h.eval()
    h.requires_grad_(False)
    x_lo, x_hi = (np.asarray(b, dtype=float).reshape(-1) for b in x_box)
    u_lo, u_hi = (np.asarray(b, dtype=float).reshape(-1) for b in u_box)
    n_x = x_lo.size
    lo, hi = np.concatenate([x_lo, u_lo]), np.concatenate([x_hi, u_hi])

    def verify() -> Any:
        return verifier(h)

    targets = tuple(targets)
    report = verify()
    for t in targets:
        if t not in report.violations:
            raise ProblemError(
                f"target {t!r} is not a check name; choose from {list(report.violations)}"
            )
    result = RefinementResult(barrier=h, reports=[report], targets=targets)
    best_key, best_round, best_state = _score(report, targets), 0, copy.deepcopy(h.state_dict())
    rng = np.random.default_rng(seed)
    pool_x = np.zeros((0, n_x))
    pool_u = np.zeros((0, u_lo.size))
    spacing = np.asarray(report.settings["sampler"].get("spacing", 0.02 * (hi - lo)))

    def record(r: int, added: int, parts: dict[str, float]) -> None:
        rep = result.reports[-1]
        result.history.append(
            {
                "round": r,
                "violations": dict(rep.violations),
                "rates": dict(rep.rates),
                "counterexamples_added": added,
                "pool": int(len(pool_x)),
                "loss": parts,
            }
        )

    record(0, 0, {})
    for r in range(1, rounds + 1):
        if all(report.violations[t] == 0 for t in targets):
            break
        cx, cu = report.counterexample_points(tuple(s for s in sources if s in report.violations))
        if len(cx) == 0:
            break
        z = np.concatenate([cx, cu], axis=1)
        copies = [z]
        for _ in range(jitter_copies):
            jz = z + rng.uniform(-0.5, 0.5, size=z.shape) * spacing
            copies.append(np.clip(jz, lo, hi))
        z = np.concatenate(copies)
        pool_x = np.concatenate([pool_x, z[:, :n_x]])
        pool_u = np.concatenate([pool_u, z[:, n_x:]])
        dtype = next(h.parameters()).dtype
        lab = labels(torch.as_tensor(pool_x, dtype=dtype), torch.as_tensor(pool_u, dtype=dtype))
        pool_s = np.asarray(lab.numpy() if torch.is_tensor(lab) else lab, dtype=bool)
        parts = finetune_barrier(
            h,
            F,
            phi,
            data,
            (pool_x, pool_u, pool_s),
            gamma=gamma,
            eps=eps,
            v_max=v_max,
            weights=weights,
            steps=steps,
            lr=lr,
            batch_size=batch_size,
            pool_fraction=pool_fraction,
            seed=seed + r,
        )
        report = verify()
        result.reports.append(report)
        record(r, len(z), parts)
        key = _score(report, targets)
        if keep_best and key < best_key:
            best_key, best_round, best_state = key, r, copy.deepcopy(h.state_dict())
    if keep_best and best_round != len(result.reports) - 1:
        h.load_state_dict(best_state)
        report = result.reports[best_round]
    result.best_round = best_round if keep_best else len(result.reports) - 1
    result.converged = all(report.violations[t] == 0 for t in targets)
    return result
