"""gma: Granular Micromechanics Approach for transversely isotropic packings,
and the tools that connect it to discrete simulations (YADE and the in-house
engine ``gma.pma``).

``gma`` never imports YADE. The modules that YADE's own Python imports (``gma.scene``,
``gma.record``, ``gma.hertz``, ``gma.conventions``, ``gma.geometry``, ``gma.packing``,
``gma.progress``, ``gma.compaction``, ``gma.parallel``, ``gma.yade_process``) use the
standard library and numpy alone.

Importing gma before numpy fixes the CPU kernels numpy and its BLAS choose at load time, and
the BLAS's thread count (:func:`pin_cpu_kernels`), so that a run gives the same numbers on any
x86-64 CPU with AVX2, whatever its number of cores.
"""
import os as _os
import sys as _sys

__version__ = "0.1.0"

# numpy's AVX-512 code paths, which a CPU without AVX-512 never takes, each with the
# /proc/cpuinfo flags it needs (numpy's own definitions of the groups)
NUMPY_AVX512 = {
    "AVX512F": {"avx512f"},
    "AVX512CD": {"avx512cd"},
    "AVX512_KNL": {"avx512er", "avx512pf"},
    "AVX512_KNM": {"avx5124fmaps", "avx5124vnniw", "avx512_vpopcntdq"},
    "AVX512_SKX": {"avx512vl", "avx512bw", "avx512dq"},
    "AVX512_CLX": {"avx512_vnni"},
    "AVX512_CNL": {"avx512ifma", "avx512vbmi"},
    "AVX512_ICL": {"avx512_vbmi2", "avx512_bitalg", "avx512_vpopcntdq"},
    "AVX512_SPR": {"avx512_fp16"},
}


def numpy_avx512_features(flags) -> str:
    """The numpy AVX-512 features this CPU has (its /proc/cpuinfo ``flags``), space-separated:
    the ones to disable.  Only those: numpy warns at import about every name of
    NPY_DISABLE_CPU_FEATURES that the CPU lacks (Debian's numpy 1.24 in each YADE run did)."""
    if "avx512f" not in flags:
        return ""
    return " ".join(name for name, need in NUMPY_AVX512.items() if need <= set(flags))


def _cpu_flags() -> set:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def pin_cpu_kernels(environ=_os.environ, flags=None) -> dict:
    """Set, where unset, OPENBLAS_CORETYPE = Haswell (OpenBLAS's AVX2 kernels; only on a CPU
    with AVX2 and FMA), NPY_DISABLE_CPU_FEATURES = the AVX-512 features the CPU has (none on a
    CPU without AVX-512, where numpy cannot take them anyway) and OPENBLAS_NUM_THREADS = 1.  Returns what is in effect.  Why: OpenBLAS and numpy pick their kernels by the CPU at
    load time, and kernels of other vector widths round differently (the last digits of the
    measured energies, and through the factorisations the path itself); with these pinned, a
    machine with AVX-512 runs the kernels one without it runs.  OpenBLAS also splits its sums
    over as many threads as the machine has cores, and the split rounds differently: the
    packing of demo moved by 1e-4 m, paper10's by 7e-7 m, between one and two threads, so
    without the pin a packing depended on the machine's core count.  Effective only before
    numpy is imported (gma's own entry points import gma first); a value already set is kept,
    to override the pin."""
    flags = _cpu_flags() if flags is None else flags
    if {"avx2", "fma"} <= flags:
        environ.setdefault("OPENBLAS_CORETYPE", "Haswell")
    avx512 = numpy_avx512_features(flags)
    if avx512:
        environ.setdefault("NPY_DISABLE_CPU_FEATURES", avx512)
    environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    return {"openblas_coretype": environ.get("OPENBLAS_CORETYPE", ""),
            "numpy_disabled_cpu_features": environ.get("NPY_DISABLE_CPU_FEATURES", ""),
            "openblas_num_threads": environ.get("OPENBLAS_NUM_THREADS", "")}


def cpu_kernels_pinned(environ=_os.environ) -> bool:
    """Whether OpenBLAS's kernels are pinned in this process (OPENBLAS_CORETYPE set: by
    :func:`pin_cpu_kernels` before numpy loaded, or by whoever started the process).  When
    gma is imported after numpy and nobody set it, OpenBLAS has chosen by the CPU."""
    return bool(environ.get("OPENBLAS_CORETYPE"))


_NUMPY_WAS_LOADED = "numpy" in _sys.modules
if not _NUMPY_WAS_LOADED:
    pin_cpu_kernels()
