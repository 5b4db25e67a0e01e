"""The solver comparison study: instance sets, references, the runner and the report.

Every installed QP back-end is run on the filter QPs that closed loops actually
produce (harvested by ``safefilter.experiments.harvest``) and on a seeded set of
deliberately hard instances (``solvers.study.hard``). Each solve is compared
with a high-accuracy reference (``solvers.study.reference``), and the report
(``solvers.study.report``) gives success rates, status counts, accuracy and
timing per solver, with a performance profile. Nothing here imports
``safefilter`` (imports flow ``solvers ← safefilter``).
"""

from __future__ import annotations

from .configs import SolverConfig, default_configs
from .hard import HARD_CLASSES, hard_instances
from .instances import InstanceSet, load_instances, save_instances
from .measure import run_config
from .reference import Reference, compute_references, kkt_residual, reference_solution
from .report import write_report
from .runner import StudyResult, run_study

__all__ = [
    "HARD_CLASSES",
    "InstanceSet",
    "Reference",
    "SolverConfig",
    "StudyResult",
    "compute_references",
    "default_configs",
    "hard_instances",
    "kkt_residual",
    "load_instances",
    "reference_solution",
    "run_config",
    "run_study",
    "save_instances",
    "write_report",
]
