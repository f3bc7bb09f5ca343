"""The numeric kernels a dataset's bytes depend on, pinned so that machines with different CPUs build the same bytes.

A rollout feeds every action back into MuJoCo, so one rounding difference in the actor's matrix-vector
product grows into a different trajectory. numpy picks its kernels by the CPU it finds: OpenBLAS's gemv
(Haswell kernels on AVX2, SkylakeX on AVX-512) and numpy's own AVX-512 loops (tanh, exp). Measured: the
same ``collect build`` under OpenBLAS's Haswell and Katmai kernels differs from the first action on, and
``hopper-mod-medium``, built on an AVX-512 machine, rebuilds to other episodes on an AVX2 one.

``pin()`` selects the AVX2 paths, which every machine this project runs on has, before numpy loads;
``python -m lmap_client.collect`` (datasets) and ``python -m lmap_client.evaluate`` (an actor policy's
episodes, e.g. the baselines') call it first.
It leaves the kernels alone where the CPU lacks AVX2 or FMA, or where ``LMAP_NATIVE_KERNELS=1`` asks for
the CPU's own (e.g. to reproduce a dataset built before the pin). ``in_use()`` says what numpy actually
runs; every dataset records it in its metadata, so a rebuild that differs says why.
"""

from __future__ import annotations

import ctypes
import importlib
import os
import sys

PINNED = {"OPENBLAS_CORETYPE": "Haswell", "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR"}
OPT_OUT = "LMAP_NATIVE_KERNELS"


def _cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def pin() -> bool:
    """Select the pinned kernels for numpy to load; True where they will be in force.

    Must run before numpy is first imported (the variables are read when its libraries load)."""
    if os.environ.get(OPT_OUT) == "1" or "numpy" in sys.modules or not {"avx2", "fma"} <= _cpu_flags():
        return False
    os.environ.update(PINNED)
    return True


def _openblas_core() -> str:
    """The name of the kernel set numpy's OpenBLAS chose (``Haswell``, ``SkylakeX``, ...)."""
    try:
        with open("/proc/self/maps") as f:
            paths = {line.split()[-1] for line in f if "openblas" in line and line.rstrip().endswith(".so")}
    except OSError:
        return "unknown"
    for path in sorted(paths):
        lib = ctypes.CDLL(path)
        for symbol in ("scipy_openblas_get_corename64_", "scipy_openblas_get_corename", "openblas_get_corename"):
            fn = getattr(lib, symbol, None)
            if fn is not None:
                fn.restype = ctypes.c_char_p
                return str(fn().decode())
    return "unknown"


def in_use() -> dict[str, str]:
    """The kernels this process's numpy runs (recorded in every dataset's metadata)."""
    import numpy as np

    np.ones((2, 2)) @ np.ones(2)  # loads OpenBLAS if nothing has yet
    try:
        umath = importlib.import_module("numpy._core._multiarray_umath")
    except ImportError:  # numpy < 2
        umath = importlib.import_module("numpy.core._multiarray_umath")
    simd = [f for f in umath.__cpu_dispatch__ if umath.__cpu_features__.get(f)]
    return {"blas_kernel": _openblas_core(), "numpy_simd": " ".join(simd) or "baseline",
            "kernels_pinned": "yes" if all(os.environ.get(k) == v for k, v in PINNED.items()) else "no"}
