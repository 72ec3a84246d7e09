"""Builds companion._rnn from cext/ with the system compiler (everything else is in pyproject.toml).

Flags are portable by default: -O3, C99, FMA contraction allowed, no -march=native and no
-ffast-math (it would remove the NaN checks). The x86-64 build carries AVX-512, AVX2 and baseline
forward passes and picks one at run time. Environment:
  COMPANION_NATIVE=1  tune for this CPU (-march=native, or -mcpu=native on aarch64): for the Pi.
  COMPANION_WERROR=1  warnings are errors (CI).
  COMPANION_SANITIZE=1  ASan + UBSan (no recovery), for scripts/sanitize_binding.sh only: the
                        module then needs libasan preloaded into the interpreter.
"""

import os
import platform
import shlex

from setuptools import Extension, setup

native = os.environ.get("COMPANION_NATIVE", "") not in ("", "0")
flags = ["-O3", "-std=c99", "-ffp-contract=fast", "-Wall", "-Wextra", "-Wno-psabi"]
if native:
    flags.append("-mcpu=native" if platform.machine() in ("aarch64", "arm64") else "-march=native")
if os.environ.get("COMPANION_WERROR", "") not in ("", "0"):
    flags.append("-Werror")
sanitize = os.environ.get("COMPANION_SANITIZE", "") not in ("", "0")
link_flags = []
if sanitize:
    san = ["-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-fno-omit-frame-pointer"]
    flags += ["-g", *san]
    link_flags += san
# The module records how it was built (companion._rnn.build_info()).
define = [
    ("CMP_BUILD_FLAGS", '"' + shlex.join(flags).replace('"', "") + '"'),
    ("CMP_NATIVE", "1" if native else "0"),
]

setup(
    ext_modules=[
        Extension(
            "companion._rnn",
            sources=[
                "cext/module.c",
                "cext/cmp_model.c",
                "cext/cmp_kernels.c",
                "cext/cmp_thesis.c",
                "cext/cmp_stream.c",
                "cext/cmp_engine.c",
                "cext/engine_module.c",
                "cext/cmp_dronecan.c",
                "cext/dronecan_module.c",
                "cext/cmp_canio.c",
                "cext/canio_module.c",
                "cext/cmp_intake.c",
                "cext/intake_module.c",
            ],
            depends=[
                "cext/cmp_rnn.h",
                "cext/cmp_vmath.h",
                "cext/cmp_forward_tmpl.h",
                "cext/cmp_internal.h",
                "cext/cmp_engine.h",
                "cext/module_shared.h",
                "cext/cmp_can.h",
                "cext/cmp_intake.h",
            ],
            include_dirs=["cext"],
            extra_compile_args=flags,
            extra_link_args=link_flags,
            define_macros=define,
            libraries=["m"],
        )
    ]
)
