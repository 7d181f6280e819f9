"""The compiled parts, both optional: the fused validation pass
(gtsam_rotfit/core/_fastcheck.c) and the compressed set factors' normal
equations (gtsam_rotfit/factors/_fastnormal.c). Where they cannot be built
(no C compiler), the install goes on and the same work runs in numpy
(gtsam_rotfit.core.validation.FUSED and gtsam_rotfit.factors.whitening.COMPILED
say which). Everything else is in pyproject.toml."""

import sys

from setuptools import Extension, setup

# no contraction of a * b + c into fused multiply-adds (GCC and Clang
# contract by default where the target has FMA, e.g. aarch64): the kernel
# must round as numpy's elementwise operations do; and no -ffast-math from
# the environment's CFLAGS (it would drop the NaN and infinity tests)
_FLAGS = [] if sys.platform == "win32" else ["-ffp-contract=off", "-fno-fast-math"]

setup(
    ext_modules=[
        Extension("gtsam_rotfit.core._fastcheck", ["gtsam_rotfit/core/_fastcheck.c"], optional=True,
                  extra_compile_args=_FLAGS),
        Extension("gtsam_rotfit.factors._fastnormal", ["gtsam_rotfit/factors/_fastnormal.c"], optional=True,
                  extra_compile_args=_FLAGS),
    ]
)
