"""Build of the one compiled module, ``learning._fused_step`` (the learned filter's step
in C, ``learning.fused_filter``). Everything else is in pyproject.toml. The extension is
optional: without a C compiler the install still succeeds and the numpy filter runs."""

import sys

from setuptools import Extension, setup

COMPILE_ARGS = [] if sys.platform == "win32" else ["-O3", "-std=gnu11", "-ffp-contract=fast"]

setup(
    ext_modules=[
        Extension(
            "learning._fused_step",
            sources=["learning/_fused_step.c"],
            extra_compile_args=COMPILE_ARGS,
            optional=True,
        )
    ]
)
