"""Network-independent fitting machinery: device, seeding, splits, the epoch loop, logs.

``fit`` minimises a mean loss over mini-batches with Adam (learning rate η from
``settings.<name>_lr``) under a cosine schedule from η down to
``η · settings.lr_decay`` over the epochs; after every epoch it evaluates the
validation loss (or ``select(row)``), keeps the state of the best epoch and stops
after ``patience`` epochs without improvement. ``split_indices`` draws the
shuffled (train, validation) split; ``TrainingLog`` records every epoch and writes
``NAME_log.csv`` and ``.json``.
"""

from __future__ import annotations

import csv
import io
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from solvers.atomic_io import atomic_write_json, atomic_write_text

from .presets import TrainSettings

__all__ = [
    "select_device",
    "seed_everything",
    "TrainingLog",
    "split_indices",
    "fit",
    "to_tensor",
]


def select_device(device: str | torch.device | None = None) -> torch.device:
    """``device`` if given, else CUDA when available, else the CPU."""
    if device is not None:
        return torch.device(device)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def seed_everything(seed: int) -> None:
    """Seed torch (CPU and CUDA) for a reproducible initialization and batch order."""
    torch.manual_seed(int(seed))


@dataclass
class TrainingLog:
    """Per-epoch records of one network's training."""

    name: str
    rows: list[dict[str, float]] = field(default_factory=list)
    best_epoch: int = -1
    best_val: float = math.inf
    seconds: float = 0.0
    stopped_early: bool = False

    def summary(self) -> dict[str, Any]:
        """Best epoch and loss, time, epochs run."""
        return {
            "best_epoch": self.best_epoch,
            "best_val": self.best_val,
            "epochs": len(self.rows),
            "seconds": self.seconds,
            "stopped_early": self.stopped_early,
            **(
                {"final": self.rows[self.best_epoch]}
                if 0 <= self.best_epoch < len(self.rows)
                else {}
            ),
        }

    def write(self, directory: Path) -> None:
        """``NAME_log.csv`` and ``NAME_log.json`` in ``directory`` (atomically)."""
        directory.mkdir(parents=True, exist_ok=True)
        keys = sorted({k for row in self.rows for k in row}, key=lambda k: (k != "epoch", k))
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=keys)
        writer.writeheader()
        writer.writerows(self.rows)
        atomic_write_text(directory / f"{self.name}_log.csv", buf.getvalue())
        atomic_write_json(
            directory / f"{self.name}_log.json", {"summary": self.summary(), "epochs": self.rows}
        )


def split_indices(
    count: int, fraction: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Shuffled (train, validation) index arrays; at least one of each when count ≥ 2."""
    perm = rng.permutation(count)
    n_val = int(round(fraction * count))
    if count >= 2:
        n_val = min(max(n_val, 1), count - 1)
    return perm[n_val:], perm[:n_val]


def fit(
    model: nn.Module,
    name: str,
    n_train: int,
    settings: TrainSettings,
    batch_loss: Any,
    val_loss: Any,
    progress: bool,
    device: torch.device,
    select: Any = None,
) -> TrainingLog:
    """Adam with cosine decay and early stopping; keeps the best validation state.

    ``name`` is the network's (``dynamics``, ``policy``, ``barrier``): its batch size,
    epochs and learning rate are ``settings.<name>_batch``, ``_epochs``, ``_lr``; the
    early-stopping patience ``settings.<name>_patience`` where set, else ``patience``.
    ``select(row) -> float`` ranks the epochs' log rows (lower is better; default the
    validation loss): the best one's state is kept and patience counts from it.
    """
    from tqdm.auto import tqdm

    batch = int(getattr(settings, f"{name}_batch"))
    epochs = int(getattr(settings, f"{name}_epochs"))
    lr = float(getattr(settings, f"{name}_lr"))
    own = getattr(settings, f"{name}_patience", None)
    patience = int(settings.patience if own is None else own)

    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs, eta_min=lr * settings.lr_decay)
    log = TrainingLog(name)
    best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    since_best = 0
    best_score = math.inf
    start = time.perf_counter()
    bar = tqdm(range(epochs), desc=f"train {name}", unit="epoch", disable=not progress, leave=False)
    for epoch in bar:
        model.train()
        perm = torch.randperm(n_train, device=device)
        total, count = 0.0, 0
        extras: dict[str, float] = {}
        for i in range(0, n_train, batch):
            idx = perm[i : i + batch]
            loss, parts = batch_loss(idx)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
            count += len(idx)
            for k, v in parts.items():
                extras[f"train_{k}"] = extras.get(f"train_{k}", 0.0) + v * len(idx)
        sched.step()
        model.eval()
        val, val_parts = val_loss()
        row = {
            "epoch": epoch,
            "train_loss": total / max(count, 1),
            "val_loss": val,
            "lr": opt.param_groups[0]["lr"],
            "seconds": time.perf_counter() - start,
        }
        row.update({k: v / max(count, 1) for k, v in extras.items()})
        row.update({f"val_{k}": v for k, v in val_parts.items()})
        log.rows.append(row)
        score = val if select is None else float(select(row))
        if score < best_score:
            best_score = score
            log.best_val, log.best_epoch, since_best = val, epoch, 0
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        else:
            since_best += 1
        bar.set_postfix(train=f"{row['train_loss']:.3g}", val=f"{val:.3g}")
        if since_best >= patience:
            log.stopped_early = True
            break
    bar.close()
    model.load_state_dict(best_state)
    model.eval()
    log.seconds = time.perf_counter() - start
    return log


def to_tensor(a: np.ndarray, device: torch.device) -> torch.Tensor:
    """``a`` as a float32 tensor on ``device``."""
    return torch.as_tensor(np.asarray(a), dtype=torch.float32, device=device)
