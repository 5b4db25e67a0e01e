"""The solver configurations the study compares, and the default set of them.

A *configuration* is one way of solving: a back-end, its settings and its
matrix format. The default configurations are each qpsolvers solver with
dense and with sparse input, OSQP direct warm-started (instances in their
recorded order), OSQP direct and qpsolvers' OSQP at OSQP's own default
tolerances (to show what the tightened ``SETTINGS`` buy), the cvxpy back-end,
and the closed form where it applies.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import Any

from ..exceptions import ProblemError
from ..problem import ICBFProblem

__all__ = ["OSQP_TOLERANCE_KEYS", "SolverConfig", "default_configs", "jsonable"]

OSQP_TOLERANCE_KEYS = (
    "eps_abs",
    "eps_rel",
    "eps_prim_inf",
    "eps_dual_inf",
    "max_iter",
    "check_termination",
)
"""The settings the tightened OSQP ``SETTINGS`` change; dropping them gives OSQP's defaults."""


@dataclass(frozen=True, eq=False)
class SolverConfig:
    """One way of solving the study's instances.

    Parameters
    ----------
    name : str
        Label in the report (``"osqp[sparse]"``, ``"osqp_direct[default-tol]"``).
    factory : callable () -> back-end
        Makes a fresh back-end (an object with ``solve(problem, **options)``
        returning an ``ICBFSolution``); called once per pass.
    options : dict
        Keyword options passed to every ``solve`` call.
    applies : callable (ICBFProblem) -> bool, or None
        Instances the configuration is defined on (the closed form: one row,
        no bounds); None means all.
    settings : dict
        The solver settings in effect, for the report (JSON-serialisable).
    """

    name: str
    factory: Callable[[], Any]
    options: dict[str, Any] = field(default_factory=dict)
    applies: Callable[[ICBFProblem], bool] | None = None
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def slug(self) -> str:
        """A file-name-safe form of ``name``."""
        return re.sub(r"[^A-Za-z0-9_.-]+", "_", self.name).strip("_")


def jsonable(d: dict[str, Any]) -> dict[str, Any]:
    """``d`` with every value that is not a JSON scalar replaced by its ``repr``."""
    return {
        k: (v if isinstance(v, (int, float, str, bool, type(None))) else repr(v))
        for k, v in d.items()
    }


def _returns(backend: Any) -> Callable[[], Any]:
    """A factory for a stateless back-end: every pass may share the registered instance."""
    return lambda: backend


def _closed_form_applies(problem: ICBFProblem) -> bool:
    return problem.closed_form_applies


def default_configs(only: Sequence[str] | None = None) -> list[SolverConfig]:
    """Every configuration installed here, optionally filtered.

    Parameters
    ----------
    only : sequence of str or None
        Keep configurations whose name, or whose back-end name (the part before
        ``[``), is listed. Unknown names raise ``ProblemError``.
    """
    from .. import registry
    from ..backends._qpsolvers_base import QpsolversBackend

    names = registry.available_solvers()
    configs: list[SolverConfig] = []
    if "closed_form" in names:
        cf = registry.get_backend("closed_form")
        configs.append(
            SolverConfig(
                "closed_form",
                _returns(cf),
                applies=_closed_form_applies,
                settings={"eps": 1e-12},
            )
        )
    if "osqp_direct" in names:
        from ..backends.osqp_direct_ import SETTINGS as OSQP_SETTINGS
        from ..backends.osqp_direct_ import OSQPDirectBackend

        tight = dict(OSQP_SETTINGS)
        loose = {k: v for k, v in tight.items() if k not in OSQP_TOLERANCE_KEYS}
        configs.append(
            SolverConfig("osqp_direct", partial(OSQPDirectBackend, tight), settings=jsonable(tight))
        )
        configs.append(
            SolverConfig(
                "osqp_direct[default-tol]",
                partial(OSQPDirectBackend, loose),
                settings=jsonable({**loose, "eps_abs": 1e-3, "eps_rel": 1e-3, "max_iter": 4000}),
            )
        )
    if "daqp_direct" in names:
        from ..backends.daqp_direct_ import SETTINGS as DAQP_SETTINGS
        from ..backends.daqp_direct_ import DAQPDirectBackend

        configs.append(
            SolverConfig(
                "daqp_direct",
                partial(DAQPDirectBackend, dict(DAQP_SETTINGS)),
                settings=jsonable(DAQP_SETTINGS),
            )
        )
    for name in names:
        backend = registry.get_backend(name)
        if not isinstance(backend, QpsolversBackend):
            continue
        for sparse in (False, True):
            label = f"{name}[{'sparse' if sparse else 'dense'}]"
            configs.append(
                SolverConfig(
                    label,
                    _returns(backend),
                    options={"sparse": sparse},
                    settings=jsonable(backend.settings),
                )
            )
        if name == "osqp":
            configs.append(
                SolverConfig(
                    "osqp[sparse,default-tol]",
                    partial(QpsolversBackend, "osqp", {}, True),
                    settings={"eps_abs": 1e-3, "eps_rel": 1e-3, "max_iter": 4000},
                )
            )
    if "cvxpy" in names:
        from ..backends.cvxpy_ import SETTINGS as CVXPY_SETTINGS
        from ..backends.cvxpy_ import CvxpyBackend

        configs.append(SolverConfig("cvxpy", CvxpyBackend, settings=jsonable(CVXPY_SETTINGS)))
    if only:
        wanted = set(only)
        kept = [c for c in configs if c.name in wanted or c.name.split("[")[0] in wanted]
        known = {c.name for c in configs} | {c.name.split("[")[0] for c in configs}
        unknown = sorted(wanted - known)
        if unknown:
            raise ProblemError(
                f"unknown solver configuration(s) {unknown}; available: {sorted(known)}"
            )
        configs = kept
    return configs
