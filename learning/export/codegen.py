"""C source and header of a ``StepFunction``, by CasADi's code generator.

``generate_c(step, out_dir)`` writes ``icbf_filter.c`` and ``icbf_filter.h``: the
functions ``icbf_step`` (the whole filter step, ``learning.export.step``),
``icbf_dynamics`` (F_θ) and ``icbf_barrier`` (h_θ) with CasADi's calling convention,
weights embedded as constant arrays, nothing needed beyond the C standard library and
libm. ``real="float"`` makes every quantity a float32 (``casadi_real``).

[choice] The generated file's runtime helpers are rewritten, as text, for speed:

- CasADi's ``casadi_mtimes_dense`` (3.6) accumulates ``W a`` row by row with the inner
  loop striding through the column-major W, which compilers do not vectorize; the
  replacement adds the same terms in the same order (each output element adds
  k = 0, 1, … in turn; the compiler fuses each product and sum into one multiply-add
  where the CPU has one) in blocks of rows whose accumulators fill 512 bytes (128
  floats or 64 doubles: the sixteen 256-bit registers of AVX2, eight of AVX-512), the
  inner loop over contiguous memory. A block that size gives the core 16 independent
  chains of multiply-adds, enough to hide their latency (about 4 cycles, 2 issued a
  cycle); blocks of 32 rows left the float32 step latency-bound (docs/deployment.md);
- ``casadi_fmax`` and ``casadi_fmin`` call libm's fmax/fmin (ReLU is ``fmax(0, z)``);
  they become the comparisons ``(x > y || y != y) ? x : y`` (and ``<``), which return
  what C99's functions return for NaN, ±inf and every ordered pair, and vectorize;
- every helper is made ``static``: in a shared library an exported helper may be
  interposed, so the compiler calls it through the PLT instead of inlining it;
- in a float build, ``tanh`` becomes ``casadi_tanh_float`` (``FLOAT_TANH``): libm's
  tanh and tanhf are calls the compiler cannot vectorize (about 22 ns each on an AMD
  EPYC, 1,024 of them a vehicle step), while this one is arithmetic only, computed in
  double: ``tanh a = (e − 1)/(e + 1)`` with ``e = exp(2a) = (exp(a/4))⁸``, exp on
  [0, 2.5] by its Taylor polynomial of degree 16 (truncation below 3e-9 relative, then
  raised to the 8th power), ``a`` clamped to 10 (tanh 10 rounds to 1 in float),
  ``tanh x = x`` for |x| < 2⁻¹² (the cubic term is below half an ulp there), the sign
  copied, NaN passed through. Its float result is within 1 ulp of libm's double tanh
  rounded to float on every float in [0, 12) (``tests/test_export.py``). It is
  inlined (``always_inline`` under GCC and Clang: at twelve call sites the compiler
  would otherwise call it, element by element), and built with ``-fno-trapping-math``
  (``learning.export.compiled.CFLAGS``) a loop of it vectorizes, about 3 ns an
  element. libm's own vector tanh is declared only under ``-ffast-math``,
  which would change the step's NaN and ±inf results.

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
    "FLOAT_TANH",
    "contiguous_products",
    "float_tanh",
    "generate_c",
    "replace_helper",
]

C_NAME = "icbf_filter"
"""Stem of the generated C source and header."""

REALS = ("double", "float")
"""The ``casadi_real`` types the C can be generated in."""

_MTIMES_DENSE = """#define CASADI_MTIMES_BLOCK ((casadi_int) (512 / sizeof(casadi_real)))
void casadi_mtimes_dense(const casadi_real* x, casadi_int nrow_x,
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
  blocked = nrow_x - nrow_x % CASADI_MTIMES_BLOCK;
  for (i=0; i<ncol_y; ++i) {
    casadi_real* zc = z + i*nrow_x;
    const casadi_real* yc = y + i*ncol_x;
    for (j=0; j<blocked; j+=CASADI_MTIMES_BLOCK) {
      casadi_real acc[CASADI_MTIMES_BLOCK];
      for (jj=0; jj<CASADI_MTIMES_BLOCK; ++jj) acc[jj] = zc[j+jj];
      for (k=0; k<ncol_x; ++k) {
        const casadi_real* xc = x + j + k*nrow_x;
        const casadi_real yk = yc[k];
        for (jj=0; jj<CASADI_MTIMES_BLOCK; ++jj) acc[jj] += xc[jj] * yk;
      }
      for (jj=0; jj<CASADI_MTIMES_BLOCK; ++jj) zc[j+jj] = acc[jj];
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

FLOAT_TANH = """#if defined(__GNUC__)
#define CASADI_TANH_INLINE __attribute__((always_inline)) inline
#else
#define CASADI_TANH_INLINE inline
#endif
static CASADI_TANH_INLINE casadi_real casadi_tanh_float(casadi_real x) {
  double a = fabs((double) x), z, y, e;
  z = (a < 10.0 ? a : 10.0) * 0.25;
  y = ((((((((((((((((1.0/20922789888000.0 * z + 1.0/1307674368000.0) * z
      + 1.0/87178291200.0) * z + 1.0/6227020800.0) * z + 1.0/479001600.0) * z
      + 1.0/39916800.0) * z + 1.0/3628800.0) * z + 1.0/362880.0) * z + 1.0/40320.0) * z
      + 1.0/5040.0) * z + 1.0/720.0) * z + 1.0/120.0) * z + 1.0/24.0) * z + 1.0/6.0) * z
      + 0.5) * z + 1.0) * z + 1.0);
  e = y * y;
  e = e * e;
  e = e * e;
  e = (e - 1.0) / (e + 1.0);
  e = a < 0.000244140625 ? a : e;
  e = copysign(e, (double) x);
  return x != x ? x : (casadi_real) e;
}
"""
"""tanh for ``casadi_real`` float (see the module doc): exp(2a) as the 8th power of
exp(a/4)'s Taylor polynomial, in double, branch-free so that loops of it vectorize."""

_TANH_CALL = re.compile(r"(?<![A-Za-z0-9_])tanh\(")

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


def float_tanh(source: str) -> str:
    """``source`` with every ``tanh(`` call of a float build (``#define casadi_real
    float``) made a ``casadi_tanh_float(`` call, the helper defined after the includes;
    a double build is returned unchanged."""
    if "#define casadi_real float" not in source or not _TANH_CALL.search(source):
        return source
    source = _TANH_CALL.sub("casadi_tanh_float(", source)
    at = source.index("#define casadi_real float")
    at = source.index("\n", at) + 1
    return source[:at] + "\n" + FLOAT_TANH + "\n" + source[at:]


def contiguous_products(source: str) -> str:
    """``source`` with its runtime helpers made fast (see the module doc): the matrix
    product replaced, fmax and fmin written as comparisons, tanh in float builds
    vectorizable, every helper ``static``."""
    for signature in _REWRITES:
        source = replace_helper(source, signature)
    return float_tanh(_HELPER.sub(r"static \1 \2", source))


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
