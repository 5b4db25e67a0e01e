"""Helpers shared by the learning tests (imported as ``helpers``: pytest puts tests/ on
the path)."""

from __future__ import annotations

from typing import Any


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
