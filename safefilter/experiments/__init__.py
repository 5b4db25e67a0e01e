"""The paper's experiments: a client of the library, not part of it.

- ``harness``: runs methods from seeded starts, per-start records (atomic,
  resumable), summaries, the report and its figures;
- ``methods``: the benchmark's rows by name (oracle, learned, NMPC, baselines);
- ``outcomes``: the per-trajectory outcome classes (reached, collision, stall, ...);
- ``harvest``: filter QPs harvested from closed loops for the solver study;
- ``figures``: trajectory plots.

Library modules (the filter core, navigation) never import this subpackage.
"""

from __future__ import annotations

__all__: list[str] = []
