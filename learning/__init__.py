"""Learning: data generation, the NMPC expert data, the three networks and their training."""

from __future__ import annotations

__all__: list[str] = []
