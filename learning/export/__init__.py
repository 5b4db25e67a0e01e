"""The learned filter step defined once, in CasADi, and generated as C.

- ``step_function(filt)``: the closed-form learned step with its guards as one
  ``casadi.Function`` (``learning.export.step``; networks in ``.networks``).
- ``export_filter(filt, out_dir)``: a self-contained C folder (source, header, README,
  example, Makefile; ``.package``).
- ``compile_filter(filt)``: the generated C compiled at run time and called from
  Python, one step or N (``.compiled``).

Importing this package imports casadi and torch (through ``learning``).
"""

from __future__ import annotations

from .codegen import REALS, generate_c
from .compiled import CompiledFilter, c_compiler, compile_filter
from .package import export_filter
from .step import STATUS, StepFunction, check_exportable, step_function

__all__ = [
    "REALS",
    "STATUS",
    "CompiledFilter",
    "StepFunction",
    "c_compiler",
    "check_exportable",
    "compile_filter",
    "export_filter",
    "generate_c",
    "step_function",
]
