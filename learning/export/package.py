"""``export_filter(filt, out_dir)``: the learned filter step as a self-contained C folder.

Writes, through ``solvers.atomic_io``::

    out_dir/icbf_filter.c, icbf_filter.h   CasADi-generated step, F_θ and h_θ (weights
                                            embedded; libm only)
    out_dir/example.c                      calls icbf_step on a few states and compares
                                            with the numpy filter's next inputs
    out_dir/Makefile                       `make run` builds and runs the example
    out_dir/README.md                      the call signature

The example's reference inputs come from ``filt.step`` itself (from a reset filter, one
state after the other, warm start carried as the C carries it).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from safefilter.filter import ICBFFilter
from solvers.atomic_io import atomic_write_text
from solvers.exceptions import ProblemError

from .codegen import C_NAME, generate_c
from .step import STATUS, StepFunction, step_function

__all__ = ["EXAMPLE_STATES", "export_filter"]

EXAMPLE_STATES = 5
"""States the example program steps through."""

_MAKEFILE = """CC ?= cc
CFLAGS ?= -O2 -fno-trapping-math

example: example.c {name}.c {name}.h
\t$(CC) $(CFLAGS) -o example example.c {name}.c -lm

run: example
\t./example

clean:
\trm -f example

.PHONY: run clean
"""


def _c_array(name: str, values: np.ndarray) -> str:
    flat = ", ".join(repr(float(v)) for v in np.asarray(values, dtype=float).ravel())
    return f"static const casadi_real {name}[{max(values.size, 1)}] = {{{flat or '0'}}};"


def _example(
    step: StepFunction, xs: np.ndarray, us: np.ndarray, expected: np.ndarray, tolerance: float
) -> str:
    n, m, k = step.n, step.m, xs.shape[0]
    shift = step.shift_size
    lines = [
        "/* Steps the generated filter through a few (x, u) pairs and prints the next",
        "   inputs beside the numpy filter's (same order, warm start carried). */",
        "#include <math.h>",
        "#include <stdio.h>",
        f'#include "{C_NAME}.h"',
        "",
        f"#define N_STATES {k}",
        _c_array("xs", xs),
        _c_array("us", us),
        _c_array("expected", expected),
        "",
        "int main(void) {",
        "  casadi_int sz_arg, sz_res, sz_iw, sz_w;",
        "  icbf_step_work(&sz_arg, &sz_res, &sz_iw, &sz_w);",
        "  static casadi_real w[ICBF_W];",
        "  static casadi_int iw[ICBF_IW];",
        "  const casadi_real* arg[ICBF_ARG];",
        "  casadi_real* res[ICBF_RES];",
        "  if (sz_w > ICBF_W || sz_iw > ICBF_IW || sz_arg > ICBF_ARG || sz_res > ICBF_RES) {",
        '    fprintf(stderr, "work arrays too small\\n");',
        "    return 1;",
        "  }",
        "  casadi_real hints[2] = {-1.0, -1.0};  /* no warm start yet */",
        f"  casadi_real shift[{max(shift, 1)}] = {{0}};",
        f"  casadi_real u_next[{m}], v[{m}], h[1], p[{m}], q[1], phi[{m}];",
        "  casadi_real status[1], guarded[1], hints_next[2];",
        "  double worst = 0.0;",
        "  icbf_step_incref();",
        "  for (int i = 0; i < N_STATES; ++i) {",
        f"    arg[0] = xs + {n} * i;",
        f"    arg[1] = us + {m} * i;",
        "    arg[2] = hints;",
        f"    arg[3] = {'shift' if shift else '0'};",
        "    res[0] = u_next; res[1] = v; res[2] = h; res[3] = p; res[4] = q;",
        "    res[5] = phi; res[6] = status; res[7] = guarded; res[8] = hints_next;",
        "    if (icbf_step(arg, res, iw, w, 0)) return 1;",
        "    hints[0] = hints_next[0];",
        "    hints[1] = hints_next[1];",
        '    printf("state %d: h = %+.6f, status %d, guarded %d, u_next =",',
        "           i, h[0], (int)status[0], (int)guarded[0]);",
        f"    for (int j = 0; j < {m}; ++j) {{",
        '      printf(" %+.12f", u_next[j]);',
        f"      double d = fabs(u_next[j] - expected[{m} * i + j]);",
        "      if (d > worst) worst = d;",
        "    }",
        '    printf("\\n");',
        "  }",
        "  icbf_step_decref();",
        '  printf("largest |u_next - numpy| = %.3e\\n", worst);',
        f"  return worst > {tolerance!r};",
        "}",
        "",
    ]
    return "\n".join(lines)


def _readme(step: StepFunction, filt: ICBFFilter, source: str, real: str) -> str:
    n, m, k = step.n, step.m, step.shift_size
    fn = step.function
    sizes = {
        "in": [(fn.name_in(i), fn.size1_in(i)) for i in range(fn.n_in())],
        "out": [(fn.name_out(i), fn.size1_out(i)) for i in range(fn.n_out())],
    }
    ins = "\n".join(
        f"| arg[{i}] | `{name}` | {size} |" for i, (name, size) in enumerate(sizes["in"])
    )
    outs = "\n".join(
        f"| res[{i}] | `{name}` | {size} |" for i, (name, size) in enumerate(sizes["out"])
    )
    codes = ", ".join(f"{c} {name}" for c, name in STATUS.items())
    guards = [g.name for g in filt.guards]
    return f"""# Learned ICBF filter step in C

Generated by `learning.export.export_filter` from {source}: one closed-form step of the
learned integral control barrier function filter (docs/design.md §1, §2.2 of
safefilter), `n = {n}` states, `m = {m}` inputs, Δt = {filt.dt} s, guards
{", ".join(guards) or "none"}, warm start {"on" if filt.warm_start else "off"}.
Every quantity is a `casadi_real` (here `{real}`), the weights are embedded; the code
needs only the C standard library and libm.

Build and run the example (it prints the next inputs beside those of the Python filter):

    make run

## Call

```c
#include "{C_NAME}.h"
casadi_int sz_arg, sz_res, sz_iw, sz_w;
icbf_step_work(&sz_arg, &sz_res, &sz_iw, &sz_w);   /* work sizes, once */
/* arg: const casadi_real*[sz_arg], res: casadi_real*[sz_res],
   iw: casadi_int[sz_iw], w: casadi_real[sz_w]  (one set per thread) */
int failed = icbf_step(arg, res, iw, w, 0);
```

| slot | name | size |
|---|---|---:|
{ins}

| slot | name | size |
|---|---|---:|
{outs}

- `hints`: the barrier and look-ahead guards' warm-start fractions; pass −1, −1 at
  the start of a trajectory and feed `hints_next` back in at every step{
        "" if filt.warm_start else " (this filter runs without warm start: always pass −1)"
    }.
{
        f"- `shift` ({k}): the goal shift of the deadlock supervisor's policy (0 for the goal)."
        if k
        else ""
    }
- `status`: {codes}.
- `guarded`: 1 when a guard changed the step.
- `icbf_dynamics(x, u) -> f` (F_θ, {n}) and `icbf_barrier(x, u) -> h` (h_θ, 1) use the same
  convention.

Where `h ≥ 0` the pair (x, u) is safe. Work sizes here: w {fn.sz_w()}, iw {fn.sz_iw()},
arg {fn.sz_arg()}, res {fn.sz_res()}.
"""


def export_filter(
    filt: ICBFFilter,
    out_dir: str | os.PathLike[str],
    states: Any = None,
    inputs: Any = None,
    real: str = "double",
    source: str = "an ICBFFilter",
) -> list[Path]:
    """Write the C folder of ``filt``'s step (see the module doc); returns the paths.

    Parameters
    ----------
    filt : ICBFFilter
        A learned closed-form filter on the numpy adapters (``filter_from_run``).
    out_dir : path
        Created when missing; files in it are replaced.
    states, inputs : (k, n) and (k, m) arrays, optional
        The example's (x, u) pairs; default ``EXAMPLE_STATES`` seeded draws near 0.
    real : {"double", "float"}
        ``casadi_real`` of the generated code.
    source : str
        What the README names as the filter's origin (e.g. the run folder).
    """
    step = step_function(filt)
    rng = np.random.default_rng(0)
    xs = (
        0.3 * rng.standard_normal((EXAMPLE_STATES, step.n))
        if states is None
        else np.asarray(states, dtype=float)
    )
    us = (
        step.backup + 0.2 * rng.uniform(-1.0, 1.0, (xs.shape[0], step.m))
        if inputs is None
        else np.asarray(inputs, dtype=float)
    )
    if xs.ndim != 2 or xs.shape[1] != step.n or us.shape != (xs.shape[0], step.m):
        raise ProblemError(
            f"states must have shape (k, {step.n}) and inputs (k, {step.m}), got "
            f"{xs.shape}, {us.shape}"
        )
    filt.reset()
    expected = np.array([filt.step(x, u)[0] for x, u in zip(xs, us)])
    filt.reset()
    out = Path(out_dir)
    c_path, h_path = generate_c(step, out, real)
    fn = step.function
    sizes = (
        f"#define ICBF_W {max(fn.sz_w(), 1)}\n#define ICBF_IW {max(fn.sz_iw(), 1)}\n"
        f"#define ICBF_ARG {max(fn.sz_arg(), 1)}\n#define ICBF_RES {max(fn.sz_res(), 1)}\n"
    )
    tolerance = 1e-9 if real == "double" else 1e-2
    example = _example(step, xs, us, expected, tolerance).replace(
        f'#include "{C_NAME}.h"\n', f'#include "{C_NAME}.h"\n{sizes}'
    )
    written = [
        c_path,
        h_path,
        atomic_write_text(out / "example.c", example),
        atomic_write_text(out / "Makefile", _MAKEFILE.format(name=C_NAME)),
        atomic_write_text(out / "README.md", _readme(step, filt, source, real)),
    ]
    return written
