"""C source and header of a ``StepFunction``, by CasADi's code generator.

``generate_c(step, out_dir)`` writes ``icbf_filter.c`` and ``icbf_filter.h``: the
functions ``icbf_step`` (the whole filter step, ``learning.export.step``),
``icbf_dynamics`` (F_θ) and ``icbf_barrier`` (h_θ) with CasADi's calling convention,
weights embedded as constant arrays, nothing needed beyond the C standard library and
libm. ``real="float"`` makes every quantity a float32 (``casadi_real``).

[choice] The generated file's runtime helpers are rewritten, as text, for speed:

- CasADi's ``casadi_mtimes_dense`` (3.6) accumulates ``W a`` row by row with the inner
  loop striding through the column-major W, which compilers do not vectorize; the
  replacement runs the same sums in the same order (each output element adds
  k = 0, 1, … in turn, so the results are the same) in blocks of 32 rows held in
  registers, the inner loop over contiguous memory;
- ``casadi_fmax`` and ``casadi_fmin`` call libm's fmax/fmin (ReLU is ``fmax(0, z)``);
  they become the comparisons ``(x > y || y != y) ? x : y`` (and ``<``), which return
  what C99's functions return for NaN, ±inf and every ordered pair, and vectorize;
- every helper is made ``static``: in a shared library an exported helper may be
  interposed, so the compiler calls it through the PLT instead of inlining it.

The speed of the generated step, measured: docs/deployment.md.
"""

from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path
from typing import Any

import casadi as ca

from solvers.atomic_io import atomic_write_text
from solvers.exceptions import ProblemError

from .step import StepFunction

__all__ = [
    "C_NAME",
    "MTIMES_SIGNATURE",
    "REALS",
    "contiguous_products",
    "generate_c",
    "replace_helper",
]

C_NAME = "icbf_filter"
"""Stem of the generated C source and header."""

REALS = ("double", "float")
"""The ``casadi_real`` types the C can be generated in."""

_MTIMES_DENSE = """void casadi_mtimes_dense(const casadi_real* x, casadi_int nrow_x,
    casadi_int ncol_x, const casadi_real* y, casadi_int ncol_y, casadi_real* z,
    casadi_int tr) {
  casadi_int i, j, k, jj, blocked;
  if (tr) {
    for (i=0; i<ncol_y; ++i) {
      for (j=0; j<ncol_x; ++j) {
        const casadi_real* xc = x + j*nrow_x;
        const casadi_real* yc = y + i*nrow_x;
        casadi_real acc = z[j + i*ncol_x];
        for (k=0; k<nrow_x; ++k) acc += xc[k] * yc[k];
        z[j + i*ncol_x] = acc;
      }
    }
    return;
  }
  blocked = nrow_x - nrow_x % 32;
  for (i=0; i<ncol_y; ++i) {
    casadi_real* zc = z + i*nrow_x;
    const casadi_real* yc = y + i*ncol_x;
    for (j=0; j<blocked; j+=32) {
      casadi_real acc[32];
      for (jj=0; jj<32; ++jj) acc[jj] = zc[j+jj];
      for (k=0; k<ncol_x; ++k) {
        const casadi_real* xc = x + j + k*nrow_x;
        const casadi_real yk = yc[k];
        for (jj=0; jj<32; ++jj) acc[jj] += xc[jj] * yk;
      }
      for (jj=0; jj<32; ++jj) zc[j+jj] = acc[jj];
    }
    for (j=blocked; j<nrow_x; ++j) {
      casadi_real acc = zc[j];
      for (k=0; k<ncol_x; ++k) acc += x[j + k*nrow_x] * yc[k];
      zc[j] = acc;
    }
  }
}
"""


_FMAX = """casadi_real casadi_fmax(casadi_real x, casadi_real y) {
  return (x > y || y != y) ? x : y;
}
"""

_FMIN = """casadi_real casadi_fmin(casadi_real x, casadi_real y) {
  return (x < y || y != y) ? x : y;
}
"""

_HELPER = re.compile(r"^(casadi_real|casadi_int|void) (casadi_[a-z0-9_]+\()", re.MULTILINE)


MTIMES_SIGNATURE = "void casadi_mtimes_dense("
"""The start of the matrix-product helper's definition in a generated file."""

_REWRITES = {
    MTIMES_SIGNATURE: _MTIMES_DENSE,
    "casadi_real casadi_fmax(": _FMAX,
    "casadi_real casadi_fmin(": _FMIN,
}


def replace_helper(source: str, signature: str) -> str:
    """``source`` with the helper whose definition starts with ``signature`` rewritten
    (one of the module doc's); unchanged when the file has no such helper."""
    start = source.find(signature)
    if start < 0:
        return source
    end = source.index("\n}\n", start) + 3
    return source[:start] + _REWRITES[signature] + source[end:]


def contiguous_products(source: str) -> str:
    """``source`` with its runtime helpers made fast (see the module doc): the matrix
    product replaced, fmax and fmin written as comparisons, every helper ``static``."""
    for signature in _REWRITES:
        source = replace_helper(source, signature)
    return _HELPER.sub(r"static \1 \2", source)


def generate_c(
    step: StepFunction, out_dir: str | os.PathLike[str], real: str = "double"
) -> tuple[Path, Path]:
    """Write ``out_dir/icbf_filter.c`` and ``.h``; returns their paths.

    Parameters
    ----------
    step : StepFunction
        From ``learning.export.step_function``.
    out_dir : path
        Created when missing.
    real : {"double", "float"}
        The C type of every quantity (float64 or float32 arithmetic throughout).
    """
    if real not in REALS:
        raise ProblemError(f"real must be one of {REALS}, got {real!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    options: dict[str, Any] = {"with_header": True, "casadi_real": real}
    with tempfile.TemporaryDirectory() as tmp:
        generator = ca.CodeGenerator(f"{C_NAME}.c", options)
        for function in (step.function, step.dynamics, step.barrier):
            generator.add(function)
        generator.generate(tmp + os.sep)
        source = (Path(tmp) / f"{C_NAME}.c").read_text()
        header = (Path(tmp) / f"{C_NAME}.h").read_text()
    c_path = atomic_write_text(out / f"{C_NAME}.c", contiguous_products(source))
    h_path = atomic_write_text(out / f"{C_NAME}.h", header)
    return c_path, h_path
