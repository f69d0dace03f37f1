"""gma.pin_cpu_kernels: which CPU kernels numpy and OpenBLAS are held to (README, 'The same run
on another machine')."""
from __future__ import annotations

import os

import gma


def test_pins_openblas_to_avx2_kernels_only_where_the_cpu_has_them():
    env = {}
    got = gma.pin_cpu_kernels(env, flags={"sse2", "avx2", "fma"})
    assert env["OPENBLAS_CORETYPE"] == "Haswell" and got["openblas_coretype"] == "Haswell"
    assert "AVX512F" in env["NPY_DISABLE_CPU_FEATURES"].split()
    old = {}
    gma.pin_cpu_kernels(old, flags={"sse2", "avx"})          # no AVX2: Haswell would not run
    assert "OPENBLAS_CORETYPE" not in old and not gma.cpu_kernels_pinned(old)


def test_a_value_already_set_is_kept():
    env = {"OPENBLAS_CORETYPE": "SkylakeX", "NPY_DISABLE_CPU_FEATURES": ""}
    gma.pin_cpu_kernels(env, flags={"avx2", "fma"})
    assert env == {"OPENBLAS_CORETYPE": "SkylakeX", "NPY_DISABLE_CPU_FEATURES": ""}


def test_the_test_suite_runs_pinned():
    """conftest imports gma before numpy, so this process has OpenBLAS's AVX2 kernels where
    the CPU has AVX2 and FMA."""
    if {"avx2", "fma"} <= gma._cpu_flags():
        assert os.environ.get("OPENBLAS_CORETYPE") == "Haswell"
        assert gma.cpu_kernels_pinned()
    assert not gma._NUMPY_WAS_LOADED


def test_every_benchmark_imports_gma_before_numpy():
    """A benchmark that loads numpy (or scipy, pandas: they load numpy) before gma times
    unpinned kernels, so its in-process figures could differ from the runs' own."""
    import ast
    from pathlib import Path

    heavy = {"numpy", "scipy", "pandas", "matplotlib"}
    in_yade = {"yade_paper.py"}     # runs inside YADE, whose Python has loaded numpy already
    late = []
    for path in sorted((Path(__file__).resolve().parent.parent / "benchmarks").glob("*.py")):
        if path.name in in_yade:
            continue
        for node in ast.parse(path.read_text()).body:    # module-level imports, in order
            if isinstance(node, ast.Import):
                names = [a.name.split(".")[0] for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module.split(".")[0]]
            else:
                continue
            if "gma" in names:
                break
            if heavy & set(names):
                late.append(f"{path.name}: {names[0]}")
                break
    assert late == [], f"import gma first in: {late}"
