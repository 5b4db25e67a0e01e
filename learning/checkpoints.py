"""Checkpoints (state dict + JSON architecture) and the run folder's ``load_run``.

A network ``NAME`` is two files: ``NAME.pt`` (the ``state_dict``, normalization
buffers included, read with ``weights_only=True``) and ``NAME.json``
(architecture, normalization values for reading, training record). A run
folder holds::

    RUN_DIR/run.json                          system, preset, seed, dt, gamma, gain, obstacles
    RUN_DIR/data/{D_F,D_c,D_h,D_h_test}.npz   (+ .json metadata)
    RUN_DIR/models/{dynamics,policy,barrier}.pt (+ .json)
    RUN_DIR/figures/*.png, RUN_DIR/metrics.json

Wrong dimensions, a missing or corrupt file raise ``ProblemError`` naming the
file and the fix.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from solvers.atomic_io import atomic_write, atomic_write_json
from solvers.exceptions import ProblemError

from .data import package_version, system_from_spec
from .networks import build_network, check_state_shapes
from .phi import LearnedPhi

__all__ = [
    "save_network",
    "load_network",
    "write_run_config",
    "read_run_config",
    "LearnedRun",
    "load_run",
    "MODEL_NAMES",
]

MODEL_NAMES = ("dynamics", "policy", "barrier")


def _stem(path: Path | str) -> Path:
    path = Path(path)
    return path.with_suffix("") if path.suffix in (".pt", ".json") else path


def save_network(module: nn.Module, path: Path | str, info: dict[str, Any] | None = None) -> Path:
    """Write ``path.pt`` (state dict) and ``path.json`` (architecture, normalization, info).

    Both are written atomically. Returns the ``.pt`` path.
    """
    stem = _stem(path)
    pt = stem.with_suffix(".pt")
    state = {k: v.detach().cpu() for k, v in module.state_dict().items()}
    atomic_write(pt, lambda fh: torch.save(state, fh))
    arch = module.architecture()  # type: ignore[operator]
    normalization = {k: v.tolist() for k, v in state.items() if not k.startswith("mlp.")}
    atomic_write_json(
        stem.with_suffix(".json"),
        {
            "architecture": arch,
            "normalization": normalization,
            "parameters": int(sum(p.numel() for p in module.parameters())),
            "info": info or {},
            "version": package_version(),
        },
    )
    return pt


def load_network(
    path: Path | str,
    kind: str | None = None,
    state_dim: int | None = None,
    input_dim: int | None = None,
) -> nn.Module:
    """The network saved by ``save_network`` (in eval mode, on the CPU).

    ``kind``, ``state_dim`` and ``input_dim``, when given, are checked against the
    checkpoint, and a mismatch raises ProblemError.
    """
    stem = _stem(path)
    meta_path, pt = stem.with_suffix(".json"), stem.with_suffix(".pt")
    for p in (meta_path, pt):
        if not p.exists():
            raise ProblemError(f"checkpoint file {p} not found; run `safefilter train` first")
    try:
        meta = json.loads(meta_path.read_text())
        arch = meta["architecture"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ProblemError(f"checkpoint {meta_path} is corrupt ({err}); retrain it") from err
    expected = {"kind": kind, "state_dim": state_dim, "input_dim": input_dim}
    for key, want in expected.items():
        if want is not None and arch.get(key) != want:
            raise ProblemError(
                f"checkpoint {pt} has {key}={arch.get(key)!r}, expected {want!r}: it belongs "
                "to another system or network; retrain or point at the right run folder"
            )
    # Read the weights first and check the architecture against them, so a wrong or
    # tampered JSON (a negative or huge width) fails before anything is allocated.
    try:
        state = torch.load(pt, map_location="cpu", weights_only=True)
    except Exception as err:  # pickle/zip errors, EOFError, RuntimeError
        raise ProblemError(f"checkpoint {pt} is corrupt ({err}); retrain it") from err
    if not isinstance(state, dict):
        raise ProblemError(f"checkpoint {pt} does not hold a state dict")
    check_state_shapes(arch, state, source=f"checkpoint {meta_path} (weights {pt.name})")
    module = build_network(arch)
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise ProblemError(
            f"checkpoint {pt} does not match its architecture {meta_path.name} "
            f"(wrong dimensions or layers): {err}"
        ) from err
    return module.eval()


def write_run_config(run_dir: Path | str, config: dict[str, Any]) -> Path:
    """Write ``run_dir/run.json`` atomically."""
    path = Path(run_dir) / "run.json"
    atomic_write_json(path, config)
    return path


def read_run_config(run_dir: Path | str) -> dict[str, Any]:
    """``run_dir/run.json`` as a dict; missing or corrupt raises ProblemError."""
    path = Path(run_dir) / "run.json"
    if not path.exists():
        raise ProblemError(f"{path} not found; run `safefilter datagen SYSTEM --out DIR` first")
    try:
        config = json.loads(path.read_text())
        for key in ("system", "dt", "gamma", "gain", "seed"):
            config[key]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ProblemError(f"{path} is corrupt or incomplete ({err})") from err
    for key in ("dt", "gamma", "gain"):
        value = config[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ProblemError(f"{path}: {key} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ProblemError(f"{path}: {key} must be finite, got {value!r}")
    seed = config["seed"]
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ProblemError(f"{path}: seed must be a non-negative integer, got {seed!r}")
    if not isinstance(config["system"], dict):
        raise ProblemError(f"{path}: system must be a JSON object, got {config['system']!r}")
    return config


@dataclass(frozen=True, eq=False)
class LearnedRun:
    """A trained run: the system and the three networks, ready for the filter.

    Attributes
    ----------
    system : the safefilter system object (true model, obstacles, input set)
    dynamics : torch module F_θ(x (N,n), u (N,m)) -> (N,n)
    policy : torch module π_θ(x (N,n)) -> (N,m)
    barrier : torch module h_θ(x (N,n), u (N,m)) -> (N,), h ≥ 0 safe
    phi : torch module φ(x, u) -> (N,m) = ∂π_θ/∂x·F_θ − K(u − π_θ)
    gamma : float, γ₀ of γ(h) = γ₀ h (1/s)
    gain : float, K (1/s)
    dt : float, control period (s)
    config : dict, the run's ``run.json``
    run_dir : Path
    """

    system: Any
    dynamics: nn.Module
    policy: nn.Module
    barrier: nn.Module
    phi: LearnedPhi
    gamma: float
    gain: float
    dt: float
    config: dict[str, Any]
    run_dir: Path


def load_run(run_dir: Path | str) -> LearnedRun:
    """Load ``run.json`` and ``models/{dynamics,policy,barrier}`` of a run folder."""
    run_dir = Path(run_dir)
    config = read_run_config(run_dir)
    system = system_from_spec(config["system"], seed=int(config["seed"]))
    n, m = system.state_dim, system.input_dim
    nets = {
        name: load_network(run_dir / "models" / name, kind=name, state_dim=n, input_dim=m)
        for name in MODEL_NAMES
    }
    for net in nets.values():
        net.requires_grad_(False)
    gain = float(config["gain"])
    return LearnedRun(
        system=system,
        dynamics=nets["dynamics"],
        policy=nets["policy"],
        barrier=nets["barrier"],
        phi=LearnedPhi(nets["policy"], nets["dynamics"], gain),
        gamma=float(config["gamma"]),
        gain=gain,
        dt=float(config["dt"]),
        config=config,
        run_dir=run_dir,
    )
