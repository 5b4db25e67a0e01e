"""The generated C compiled at run time and called from Python as the filter's step.

``compile_filter(filt)`` generates the C of ``filt``'s step (``learning.export.codegen``),
compiles it once with the system's C compiler into a shared library (cached by the
source's hash) and returns a ``CompiledFilter`` whose ``step(x, u)`` returns what
``filt.step(x, u)`` returns: the same next input (float64, to rounding), the same
``FilterResult`` fields and guard flag, with the guards' warm-start fractions held by
the wrapper (``reset()`` forgets them).

[choice] The library is called through ``ctypes`` with argument buffers allocated once,
not through ``casadi.external``: the latter converts every argument to a CasADi matrix,
~0.1 ms per call, as long as the whole step. ``casadi.external("icbf_step", path)``
loads the same library into a CasADi graph.

The library also holds ``icbf_step_batch``: the step mapped over ``BATCH_CHUNK``
columns (CasADi ``map``), which ``step_many`` (and ``safefilter.batch.step_batch``)
calls from one thread per core: ``ctypes`` releases the GIL for the call.
"""

from __future__ import annotations

import ctypes
import hashlib
import math
import os
import shutil
import subprocess
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

import safefilter.filter as filter_module
import safefilter.filter_result as filter_result
from safefilter.filter import FilterResult, ICBFFilter
from safefilter.filter_result import closed_form_solution, non_finite_solution
from solvers.atomic_io import atomic_write_bytes, atomic_write_text
from solvers.exceptions import ProblemError

from .codegen import C_NAME, contiguous_products
from .step import NO_HINT, StepFunction, step_function

__all__ = [
    "BATCH_CHUNK",
    "PRECISIONS",
    "CompiledFilter",
    "c_compiler",
    "compile_filter",
    "compile_library",
]

BATCH_CHUNK = 512
"""Columns of one ``icbf_step_batch`` call."""

CFLAGS = ("-O3", "-march=native", "-fno-trapping-math", "-fPIC", "-shared")
"""Flags of the run-time build (this machine only: ``-march=native``). No fast-math: the
step's finiteness tests need IEEE NaN and inf. ``-fno-trapping-math`` lets the compiler
evaluate both sides of a select, so that the float build's tanh loops vectorize
(``learning.export.codegen``); it changes no value, only which floating-point exception
flags may be raised."""


_DOMAIN = float(getattr(filter_module, "DOMAIN_LIMIT", np.inf))
"""|entries| of x and u beyond which the numpy filter's own fallback answers."""


def _workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def c_compiler() -> str | None:
    """The C compiler: ``$CC``, else ``cc`` or ``gcc`` on PATH; None when there is none."""
    for name in (os.environ.get("CC"), "cc", "gcc"):
        if name and shutil.which(name):
            return name
    return None


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("model name", "flags")):
                return line
    except OSError:
        pass
    return os.uname().machine


def _cache_dir() -> Path:
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(root) / "safefilter" / "export"


def compile_library(
    step: StepFunction,
    cache_dir: str | os.PathLike[str] | None = None,
    precision: str = "float64",
) -> Path:
    """The shared library of ``step`` (and its batched map), compiled once per source.

    Raises ``ProblemError`` when no C compiler is found or the build fails.
    """
    compiler = c_compiler()
    if compiler is None:
        raise ProblemError("no C compiler found: install cc or gcc, or set $CC")
    cache = Path(cache_dir) if cache_dir is not None else _cache_dir()
    cache.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        batch = step.function.map("icbf_step_batch", "serial", BATCH_CHUNK, [], [])
        real = REAL_OF[_check_precision(precision)]
        generator = ca.CodeGenerator(f"{C_NAME}.c", {"with_header": True, "casadi_real": real})
        for function in (step.function, batch, step.dynamics, step.barrier):
            generator.add(function)
        generator.generate(tmp + os.sep)

        source = contiguous_products((folder / f"{C_NAME}.c").read_text())
        flags = list(CFLAGS)
        # -march=native: a library is this CPU's only
        stamp = " ".join([*flags, compiler, _cpu_model()])
        key = hashlib.sha256((source + stamp).encode()).hexdigest()[:16]
        target = cache / f"{C_NAME}_{key}.so"
        if target.exists():
            return target
        atomic_write_text(folder / f"{C_NAME}.c", source)
        built = folder / "step.so"
        done = subprocess.run(
            [compiler, *flags, str(folder / f"{C_NAME}.c"), "-o", str(built), "-lm"],
            capture_output=True,
            text=True,
        )
        if done.returncode != 0:
            raise ProblemError(f"compiling the generated step failed:\n{done.stderr[-2000:]}")
        atomic_write_bytes(target, built.read_bytes())
    return target


PRECISIONS = ("float64", "float32")
"""The compiled step's arithmetic: every quantity a C double, or a C float."""

REAL_OF = {"float64": "double", "float32": "float"}
_CTYPE = {"float64": ctypes.c_double, "float32": ctypes.c_float}
_DTYPE = {"float64": np.float64, "float32": np.float32}


def _check_precision(precision: str) -> str:
    if precision not in PRECISIONS:
        raise ProblemError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    return precision


class _Kernel:
    """One generated CasADi function of a loaded library, with its buffers."""

    def __init__(self, lib: ctypes.CDLL, name: str, precision: str = "float64") -> None:
        real = _CTYPE[precision]
        self.pointer = ctypes.POINTER(real)
        self.call = getattr(lib, name)
        self.call.restype = ctypes.c_int
        work = getattr(lib, f"{name}_work")
        sizes = [ctypes.c_longlong() for _ in range(4)]
        work(*[ctypes.byref(s) for s in sizes])
        n_arg, n_res, n_iw, n_w = (int(s.value) for s in sizes)
        getattr(lib, f"{name}_incref")()
        self.arg = (self.pointer * max(n_arg, 1))()
        self.res = (self.pointer * max(n_res, 1))()
        self.iw = (ctypes.c_longlong * max(n_iw, 1))()
        self.w = (real * max(n_w, 1))()

    def bind(self, inputs: list[np.ndarray], outputs: list[np.ndarray]) -> None:
        """Point the call at these buffers (kept alive by the caller)."""
        for i, a in enumerate(inputs):
            self.arg[i] = a.ctypes.data_as(self.pointer)
        for i, r in enumerate(outputs):
            self.res[i] = r.ctypes.data_as(self.pointer)

    def run(self) -> None:
        """Evaluate on the bound buffers."""
        if self.call(self.arg, self.res, self.iw, self.w, 0) != 0:
            raise ProblemError("the generated step returned an error")

    def __call__(self, inputs: list[np.ndarray], outputs: list[np.ndarray]) -> None:
        self.bind(inputs, outputs)
        self.run()


class CompiledFilter:
    """A closed-form learned ``ICBFFilter`` whose step is the generated C.

    ``reference`` is the filter it was built from; its settings are read once. A
    ``GoalSwitchingPolicy`` inside the law is read at every step (its current shift).
    """

    def __init__(
        self,
        filt: ICBFFilter,
        cache_dir: str | os.PathLike[str] | None = None,
        precision: str = "float64",
    ) -> None:
        self.precision = _check_precision(precision)
        dtype = self._dtype = _DTYPE[precision]
        self.symbolic = step_function(filt)
        self.library = compile_library(self.symbolic, cache_dir, precision)
        self._lib = ctypes.CDLL(str(self.library))
        self._step = _Kernel(self._lib, "icbf_step", precision)
        self._batches: list[_Kernel] = []
        self.reference = filt
        self.n, self.m = self.symbolic.n, self.symbolic.m
        policy = filt.law.policy
        self._switching = policy if self.symbolic.shift_size else None
        m = self.m
        self._hints = np.full(2, NO_HINT)
        self._shift = np.zeros(self.symbolic.shift_size, dtype=dtype)
        # the outputs are views of one buffer, read back in one conversion
        sizes = (m, m, 1, m, 1, m, 1, 1, 2)
        self._packed = np.zeros(sum(sizes), dtype=dtype)
        self._slices = [slice(k - size, k) for size, k in zip(sizes, np.cumsum(sizes).tolist())]
        self._out = [self._packed[part] for part in self._slices]
        self._x, self._u = np.zeros(self.n, dtype=dtype), np.zeros(m, dtype=dtype)
        self._arg_hints = np.zeros(2, dtype=dtype)
        self._step.bind(
            [self._x, self._u, self._arg_hints]
            + ([self._shift] if self.symbolic.shift_size else []),
            self._out,
        )
        self._no_bounds = np.zeros(m, dtype=bool)
        self._no_bounds.flags.writeable = False
        self._zero_slack = np.zeros(1)
        self._zero_slack.flags.writeable = False

    @property
    def law(self) -> Any:
        return self.reference.law

    @property
    def barrier(self) -> Any:
        return self.reference.barrier

    @property
    def dynamics(self) -> Any:
        return self.reference.dynamics

    @property
    def dt(self) -> float:
        return self.reference.dt

    @property
    def hints(self) -> np.ndarray:
        """The barrier and look-ahead guards' warm-start fractions (2,), −1 where none."""
        return self._hints.copy()

    def reset(self) -> None:
        """Forget the warm-start fractions (``ICBFFilter.reset``); resets the reference."""
        self._hints[:] = NO_HINT
        self.reference.reset()

    def _shift_now(self) -> np.ndarray:
        if self._switching is not None:
            shift = self._switching.shift
            self._shift[:] = 0.0 if shift is None else np.asarray(shift, dtype=float)
        return self._shift

    def step(self, x: Any, u: Any) -> tuple[np.ndarray, FilterResult]:
        """The safe next input for state x (n,) and current input u (m,) (``ICBFFilter.step``)."""
        start = time.perf_counter()
        x = np.ascontiguousarray(x, dtype=float)
        u = np.ascontiguousarray(u, dtype=float)
        if x.shape != (self.n,) or u.shape != (self.m,):
            raise ProblemError(
                f"x must have shape ({self.n},) and u ({self.m},), got {x.shape}, {u.shape}"
            )
        # NaN, inf or out of domain (‖·‖₂ > DOMAIN_LIMIT, the numpy filter's own test):
        # numpy's fallback
        if not (math.hypot(*x.tolist()) <= _DOMAIN and math.hypot(*u.tolist()) <= _DOMAIN):
            return self.reference.step(x, u)
        warm = self.reference.warm_start
        self._x[:], self._u[:] = x, u
        self._arg_hints[:] = self._hints if warm else NO_HINT
        if self.symbolic.shift_size:
            self._shift_now()  # refreshes the bound shift buffer
        self._step.run()
        packed = self._packed.astype(np.float64)
        u_next, v, h, p, q, phi, status, guarded, hints_next = (
            packed[part] for part in self._slices
        )
        if warm:
            self._hints[:] = hints_next
        if status[0] == 2.0:  # a model value is NaN/inf: numpy's result, flags and message
            sol = non_finite_solution(v, self._zero_slack, self._no_bounds)
            parts = (v, h, p, q, phi)
            return u_next, self._model_error(u_next, parts, sol, start, bool(guarded[0]))
        sol = closed_form_solution(
            v, float(q[0]), status[0] == 1.0, 0.0, self._zero_slack, self._no_bounds
        )
        result = FilterResult(
            u_next, v, h, p.reshape(1, self.m), q, phi, sol,
            time.perf_counter() - start, bool(guarded[0]),
        )  # fmt: skip
        return u_next, result

    __call__ = step

    def _model_error(
        self,
        u_next: np.ndarray,
        parts: tuple[np.ndarray, ...],
        sol: Any,
        start: float,
        guarded: bool,
    ) -> FilterResult:
        """The result of a step whose model value was NaN/inf, with the numpy filter's
        model-error flag where ``FilterResult`` has flags."""
        v, h, p, q, phi = parts
        return FilterResult(
            u_next, v, h, p.reshape(1, self.m), q, phi, sol,
            time.perf_counter() - start, guarded, (filter_result.MODEL_ERROR,),
        )  # fmt: skip

    def step_many(
        self,
        X: np.ndarray,
        U: np.ndarray,
        hints: np.ndarray | None = None,
        workers: int | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """N steps in the batched C: X (N, n), U (N, m) float64 rows, every row from the
        warm-start fractions ``hints`` (2,) (None: this filter's), on ``workers`` threads
        (None: one per core). Returns u_next (N, m), status (N,) and guarded (N,) (the
        codes of ``learning.export.step``); the filter's own fractions are left as they
        are."""
        X = np.ascontiguousarray(X, dtype=float)
        U = np.ascontiguousarray(U, dtype=float)
        N = X.shape[0]
        if X.shape != (N, self.n) or U.shape != (N, self.m):
            raise ProblemError(
                f"X must have shape (N, {self.n}) and U (N, {self.m}), got {X.shape}, {U.shape}"
            )
        base = self._hints if hints is None else np.asarray(hints, dtype=float).reshape(2)
        if not self.reference.warm_start:
            base = np.full(2, NO_HINT)
        shift = self._shift_now().copy()
        u_next, status, guarded = np.empty((N, self.m)), np.empty(N), np.empty(N)
        chunks = [(lo, min(lo + BATCH_CHUNK, N)) for lo in range(0, N, BATCH_CHUNK)]
        count = max(1, min(workers or _workers(), len(chunks)))
        while len(self._batches) < count:
            self._batches.append(_Kernel(self._lib, "icbf_step_batch", self.precision))

        def run(worker: int) -> None:
            kernel, k = self._batches[worker], BATCH_CHUNK
            dtype = self._dtype
            hint_block = np.ascontiguousarray(np.broadcast_to(base, (k, 2)), dtype=dtype)
            shift_block = np.ascontiguousarray(np.broadcast_to(shift, (k, shift.size)), dtype=dtype)
            xs, us = np.empty((k, self.n), dtype=dtype), np.empty((k, self.m), dtype=dtype)
            sizes = (self.m, self.m, 1, self.m, 1, self.m, 1, 1, 2)
            outs = [np.empty((k, size), dtype=dtype) for size in sizes]
            for lo, hi in chunks[worker::count]:
                size = hi - lo
                xs[:size], us[:size] = X[lo:hi], U[lo:hi]
                xs[size:], us[size:] = X[lo], U[lo]  # padding of the last chunk
                kernel([xs, us, hint_block] + ([shift_block] if shift.size else []), outs)
                u_next[lo:hi] = outs[0][:size]
                status[lo:hi] = outs[6][:size, 0]
                guarded[lo:hi] = outs[7][:size, 0]

        if count == 1:
            run(0)
        else:
            with ThreadPoolExecutor(count) as pool:
                list(pool.map(run, range(count)))
        return u_next, status, guarded


def compile_filter(
    filt: ICBFFilter,
    cache_dir: str | os.PathLike[str] | None = None,
    precision: str = "float64",
) -> CompiledFilter:
    """``filt`` with its step in generated, compiled C (see the module doc).

    ``precision="float32"`` generates every quantity as a C float (networks, closed
    form, guards; inputs and outputs are converted at the call): check it on your model
    first, as ``bench/compiled_step.py`` does. Raises ``ProblemError`` naming an
    unsupported setting, or when no C compiler is found."""
    return CompiledFilter(filt, cache_dir, precision)
