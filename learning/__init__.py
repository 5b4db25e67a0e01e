"""Learning: data generation, the three networks, their training and the learned filter.

docs/design.md §3: F_θ (neural ODE, one-step RK4 loss), π_θ (imitation of the NMPC
expert) and h_θ (neural ICBF with the corrected ICBF loss), with φ from π_θ
and F_θ, plugged into ``safefilter.ICBFFilter``. Importing this package
imports torch.
"""

from __future__ import annotations

from typing import Any

from .checkpoints import LearnedRun, load_network, load_run, save_network
from .data import generate_data, load_dataset
from .learned_filter import filter_from_modules, filter_from_run, supervised_filter_from_run
from .losses import barrier_loss, one_step_loss, rk4_torch
from .networks import BarrierNet, DynamicsNet, PolicyNet
from .phi import LearnedPhi, policy_derivative
from .pipeline import run_pipeline
from .presets import PRESETS, DataSettings, EvalSettings, Preset, TrainSettings, get_preset
from .training import sign_accuracy, train_all, train_barrier, train_dynamics, train_policy

__all__ = [
    "BarrierNet",
    "DataSettings",
    "DynamicsNet",
    "EvalSettings",
    "LearnedPhi",
    "LearnedRun",
    "PRESETS",
    "PolicyNet",
    "Preset",
    "TrainSettings",
    "barrier_loss",
    "filter_from_modules",
    "filter_from_run",
    "supervised_filter_from_run",
    "generate_data",
    "get_preset",
    "load_dataset",
    "load_network",
    "load_run",
    "one_step_loss",
    "policy_derivative",
    "rk4_torch",
    "run_pipeline",
    "save_network",
    "sign_accuracy",
    "train_all",
    "train_barrier",
    "train_dynamics",
    "train_policy",
    "compile_filter",
    "export_filter",
]


def export_filter(filt: Any, out_dir: Any, **options: Any) -> Any:
    """``learning.export.export_filter``: imported on first use, so that importing
    ``learning`` does not import casadi."""
    from .export import export_filter as export

    return export(filt, out_dir, **options)


def compile_filter(filt: Any, **options: Any) -> Any:
    """``learning.export.compile_filter``: imported on first use (casadi)."""
    from .export import compile_filter as compile_

    return compile_(filt, **options)
