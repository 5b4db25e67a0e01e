"""Helpers shared by the tests (imported as ``helpers``: pytest
puts tests/ on the path). Torch and the verifier are imported where used, so importing this
module needs neither."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch

    from verification import VerifySettings


def randomize_normalization(module: Any, seed: int) -> Any:
    """Random input/output normalization buffers (means ~N(0, 0.3²), stds in [0.5, 1.5))
    on a network of ``learning.networks``, so the folded affine maps are exercised."""
    import torch

    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, buf in module.named_buffers():
            if name.endswith("mean"):
                buf.copy_(0.3 * torch.randn(buf.shape, generator=g))
            elif name.endswith("std"):
                buf.copy_(0.5 + torch.rand(buf.shape, generator=g))
    return module


def quiet_settings() -> dict[str, Any]:
    """VerifySettings fields of a fast run without progress bar or figure planes."""
    from verification import LipschitzSettings, ReportSettings

    return dict(
        progress=False,
        lipschitz=LipschitzSettings(pairs=2000),
        report=ReportSettings(qp_crosscheck=8, figures=False),
    )


def grid(resolution, **checks) -> VerifySettings:
    """Quiet settings on a grid of ``resolution`` cells with ``CheckSettings(**checks)``."""
    from verification import CheckSettings, SamplingSettings, VerifySettings

    return VerifySettings(
        checks=CheckSettings(**checks),
        sampling=SamplingSettings(resolution=resolution),
        **quiet_settings(),
    )


def damping_phi(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """φ = −u: the input relaxes to zero (u̇ = −u + v)."""
    return -u


def mlp(sizes: list[int], act: type, seed: int) -> torch.nn.Sequential:
    """A float64 MLP with ``act`` between its seeded linear layers."""
    import torch

    torch.manual_seed(seed)
    layers: list[torch.nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(torch.nn.Linear(sizes[i], sizes[i + 1]).double())
        if i < len(sizes) - 2:
            layers.append(act())
    return torch.nn.Sequential(*layers)


TINY_DATA = {
    "n_random": 6,
    "random_horizon": 2.0,
    "n_expert": 4,
    "expert": "nominal",
    "n_labelled": 400,
    "n_labelled_test": 200,
    "shard_size": 3,
}
"""Data settings of the ``tiny`` preset: a few trajectories and samples, 3 per shard."""


def tiny_preset(**fields: Any) -> Any:
    """The ``small`` preset shrunk to ``TINY_DATA``, renamed ``tiny``; ``fields`` are
    further ``Preset.replace`` groups (``train={...}``, ``evaluation={...}``)."""
    from learning.presets import get_preset

    return get_preset("small").replace(name="tiny", data=TINY_DATA, **fields)


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie (Linux ``/proc`` state Z)."""
    import os
    from pathlib import Path

    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.exists() and stat.read_text().split(")")[-1].split()[0] == "Z")
