"""An instance set: ICBF problems with class labels, stored as ``.npz`` + JSON (no pickle).

The ``.npz`` holds every problem's fields as flat, concatenated arrays (the
problems have different row counts k and input dimensions m), plus per-instance
offsets; the JSON file beside it holds the set's metadata (how it was made,
seeds, notes). Both are written atomically (``solvers.atomic_io``), so an
interrupted write never leaves a truncated set behind.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic_io import atomic_savez, atomic_write_text
from ..exceptions import ProblemError
from ..problem import ICBFProblem

__all__ = ["InstanceSet", "save_instances", "load_instances"]

_FORMAT = "safefilter-icbf-instances/1"
_SLACK_MODES = ("exact", "penalty")


@dataclass(frozen=True, eq=False)
class InstanceSet:
    """A named list of ICBF problems, each with a class label and a source tag.

    Parameters
    ----------
    name : str
        The set's name (``"harvested"``, ``"hard"``, ...).
    problems : list of ICBFProblem
        In their recorded order (warm-started back-ends are run in this order).
    labels : list of str
        Instance class per problem (``"plain"``, ``"bounded"``, ...), same length.
    sources : list of str
        Where each problem came from (``"vehicle/run3/step17"``), same length.
    meta : dict
        JSON-serialisable metadata: generator, seeds, counts, notes.
    """

    name: str
    problems: list[ICBFProblem]
    labels: list[str]
    sources: list[str] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.problems)
        if len(self.labels) != n:
            raise ProblemError(
                f"labels must have one entry per problem ({n}), got {len(self.labels)}"
            )
        if not self.sources:
            object.__setattr__(self, "sources", [""] * n)
        elif len(self.sources) != n:
            raise ProblemError(
                f"sources must have one entry per problem ({n}), got {len(self.sources)}"
            )
        for i, p in enumerate(self.problems):
            if not isinstance(p, ICBFProblem):
                raise ProblemError(f"problems[{i}] must be an ICBFProblem, got {type(p).__name__}")

    def __len__(self) -> int:
        return len(self.problems)

    def __iter__(self) -> Iterator[ICBFProblem]:
        return iter(self.problems)

    @property
    def classes(self) -> list[str]:
        """Distinct labels, in order of first appearance."""
        return list(dict.fromkeys(self.labels))

    def counts(self) -> dict[str, int]:
        """Number of instances per class."""
        return dict(Counter(self.labels))

    def subset(self, indices: Sequence[int], name: str | None = None) -> InstanceSet:
        """The instances at ``indices`` (order kept), with the same metadata."""
        idx = [int(i) for i in indices]
        return InstanceSet(
            name or self.name,
            [self.problems[i] for i in idx],
            [self.labels[i] for i in idx],
            [self.sources[i] for i in idx],
            dict(self.meta),
        )

    def head(self, count: int) -> InstanceSet:
        """The first ``count`` instances (recorded order; harvests interleave classes)."""
        return self.subset(range(min(count, len(self))))

    def fingerprint(self) -> str:
        """SHA-256 of the stored arrays: results computed on another set are not reused."""
        digest = hashlib.sha256()
        arrays = _to_arrays(self)
        for key in sorted(arrays):
            arr = np.ascontiguousarray(arrays[key])
            digest.update(key.encode())
            digest.update(str(arr.dtype).encode())
            digest.update(arr.tobytes())
        return digest.hexdigest()[:16]


def _to_arrays(iset: InstanceSet) -> dict[str, np.ndarray]:
    probs = iset.problems
    ks = np.array([p.k for p in probs], dtype=np.int64)
    ms = np.array([p.m for p in probs], dtype=np.int64)

    def cat(parts: list[np.ndarray], dtype: Any = float) -> np.ndarray:
        return np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype=dtype)

    def opt_vec(get: Any) -> tuple[np.ndarray, np.ndarray]:
        has = np.array([get(p) is not None for p in probs], dtype=bool)
        vals = [
            np.asarray(get(p), dtype=float) if get(p) is not None else np.zeros(p.m) for p in probs
        ]
        return has, cat(vals)

    has_u, u = opt_vec(lambda p: p.u)
    has_phi, phi = opt_vec(lambda p: p.phi)
    has_ulb, u_lb = opt_vec(lambda p: p.u_lb)
    has_uub, u_ub = opt_vec(lambda p: p.u_ub)
    return {
        "k": ks,
        "m": ms,
        "p": cat([p.p.reshape(-1) for p in probs]),
        "q": cat([p.q for p in probs]),
        "soft": cat([p.soft for p in probs], bool),
        "v_lb": cat([p.v_lb for p in probs]),
        "v_ub": cat([p.v_ub for p in probs]),
        "has_u": has_u,
        "u": u,
        "has_phi": has_phi,
        "phi": phi,
        "dt": np.array([np.nan if p.dt is None else p.dt for p in probs], dtype=float),
        "has_u_lb": has_ulb,
        "u_lb": u_lb,
        "has_u_ub": has_uub,
        "u_ub": u_ub,
        "slack_weight": np.array([p.slack_weight for p in probs], dtype=float),
        "slack_mode": np.array([_SLACK_MODES.index(p.slack_mode) for p in probs], dtype=np.int8),
        "labels": np.array(iset.labels, dtype=np.str_),
        "sources": np.array(iset.sources, dtype=np.str_),
    }


def save_instances(iset: InstanceSet, path: str | os.PathLike[str]) -> Path:
    """Save ``iset`` to ``path`` (``.npz``) and its metadata to the ``.json`` beside it.

    Returns the ``.npz`` path. No pickled objects are written.
    """
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(".npz")
    arrays = _to_arrays(iset)
    atomic_savez(path, **arrays)
    meta = {
        "format": _FORMAT,
        "name": iset.name,
        "count": len(iset),
        "counts": iset.counts(),
        "fingerprint": iset.fingerprint(),
        "meta": iset.meta,
    }
    atomic_write_text(path.with_suffix(".json"), json.dumps(meta, indent=2))
    return path


def load_instances(path: str | os.PathLike[str]) -> InstanceSet:
    """Load a set written by ``save_instances`` (``allow_pickle=False``)."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(".npz")
    if not path.exists():
        raise ProblemError(f"no instance set at {str(path)!r}")
    meta_path = path.with_suffix(".json")
    info = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    if info and info.get("format") != _FORMAT:
        raise ProblemError(
            f"{str(meta_path)!r} has format {info.get('format')!r}, want {_FORMAT!r}"
        )
    with np.load(path, allow_pickle=False) as z:
        a = {key: z[key] for key in z.files}
    ks, ms = a["k"].astype(int), a["m"].astype(int)
    problems = []
    op = oq = om = 0
    for i, (k, m) in enumerate(zip(ks.tolist(), ms.tolist())):
        sl_m = slice(om, om + m)
        problems.append(
            ICBFProblem(
                p=a["p"][op : op + k * m].reshape(k, m),
                q=a["q"][oq : oq + k],
                soft=a["soft"][oq : oq + k],
                v_lb=a["v_lb"][sl_m],
                v_ub=a["v_ub"][sl_m],
                u=a["u"][sl_m] if a["has_u"][i] else None,
                phi=a["phi"][sl_m] if a["has_phi"][i] else None,
                dt=None if np.isnan(a["dt"][i]) else float(a["dt"][i]),
                u_lb=a["u_lb"][sl_m] if a["has_u_lb"][i] else None,
                u_ub=a["u_ub"][sl_m] if a["has_u_ub"][i] else None,
                slack_weight=float(a["slack_weight"][i]),
                slack_mode=_SLACK_MODES[int(a["slack_mode"][i])],
            )
        )
        op += k * m
        oq += k
        om += m
    return InstanceSet(
        str(info.get("name", path.stem)),
        problems,
        a["labels"].tolist(),
        a["sources"].tolist(),
        dict(info.get("meta", {})),
    )
