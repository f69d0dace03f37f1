"""gma.pin_cpu_kernels: which CPU kernels numpy and OpenBLAS are held to (README, 'The same run
on another machine')."""
from __future__ import annotations

import os

import gma


def test_pins_openblas_to_avx2_kernels_only_where_the_cpu_has_them():
    env = {}
    got = gma.pin_cpu_kernels(env, flags={"sse2", "avx2", "fma"})
    assert env["OPENBLAS_CORETYPE"] == "Haswell" and got["openblas_coretype"] == "Haswell"
    assert "NPY_DISABLE_CPU_FEATURES" not in env    # no AVX-512 to keep numpy off
    old = {}
    gma.pin_cpu_kernels(old, flags={"sse2", "avx"})          # no AVX2: Haswell would not run
    assert "OPENBLAS_CORETYPE" not in old and not gma.cpu_kernels_pinned(old)


def test_numpy_is_kept_off_exactly_the_avx512_features_the_cpu_has():
    """numpy warns at import about each disabled feature the CPU lacks, so the pin names only
    those it has; on an AVX-512 CPU, every group whose flags are all there."""
    skylake = {"avx2", "fma", "avx512f", "avx512cd", "avx512vl", "avx512bw", "avx512dq"}
    env = {}
    gma.pin_cpu_kernels(env, flags=skylake)
    assert env["NPY_DISABLE_CPU_FEATURES"].split() == ["AVX512F", "AVX512CD", "AVX512_SKX"]
    icelake = skylake | {"avx512_vnni", "avx512ifma", "avx512vbmi", "avx512_vbmi2",
                         "avx512_bitalg", "avx512_vpopcntdq"}
    assert gma.numpy_avx512_features(icelake).split() == [
        "AVX512F", "AVX512CD", "AVX512_SKX", "AVX512_CLX", "AVX512_CNL", "AVX512_ICL"]
    assert gma.numpy_avx512_features({"avx512cd", "avx2"}) == ""   # nothing without AVX512F


def test_debian_numpy_under_the_pin_imports_without_a_warning():
    """YADE's Python (Debian's numpy 1.24) inherits the pin; on this machine its import warned
    about each AVX-512 name the CPU lacks, in every YADE run."""
    import shutil
    import subprocess
    import sys

    debian = "/usr/bin/python3"
    if not shutil.which(debian) or subprocess.run([debian, "-c", "import numpy"],
                                                  capture_output=True).returncode:
        import pytest
        pytest.skip("no system python3 with numpy (Debian's python3-numpy comes with yade)")
    env = dict(os.environ)
    env.pop("NPY_DISABLE_CPU_FEATURES", None)
    gma.pin_cpu_kernels(env)
    got = subprocess.run([debian, "-W", "default", "-c", "import numpy"], env=env,
                         capture_output=True, text=True)
    assert got.returncode == 0 and "NPY_DISABLE_CPU_FEATURES" not in got.stderr, got.stderr


def test_a_value_already_set_is_kept():
    env = {"OPENBLAS_CORETYPE": "SkylakeX", "NPY_DISABLE_CPU_FEATURES": "",
           "OPENBLAS_NUM_THREADS": "4"}
    gma.pin_cpu_kernels(env, flags={"avx2", "fma"})
    assert env == {"OPENBLAS_CORETYPE": "SkylakeX", "NPY_DISABLE_CPU_FEATURES": "",
                   "OPENBLAS_NUM_THREADS": "4"}


def test_blas_runs_on_one_thread_unless_asked():
    env = {}
    assert gma.pin_cpu_kernels(env, flags=set())["openblas_num_threads"] == "1"
    assert env["OPENBLAS_NUM_THREADS"] == "1"


def test_a_packing_is_the_same_whatever_the_thread_count(tmp_path):
    """OpenBLAS splits its sums over OMP_NUM_THREADS threads (default: every core) and the
    split rounds differently; before the pin demo's packing moved by 1e-4 m between one and two
    threads, so it depended on the machine's core count."""
    import subprocess
    import sys

    import numpy as np

    env = {k: v for k, v in os.environ.items()
           if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    got = []
    for threads in ("1", "2"):
        out = tmp_path / f"packing{threads}.npz"
        subprocess.run([sys.executable, "-m", "gma", "packing", "demo", "--out", str(out)],
                       check=True, env={**env, "OMP_NUM_THREADS": threads},
                       capture_output=True)
        with np.load(out) as z:
            got.append(np.array(z["positions"]))
    assert np.array_equal(got[0], got[1])


def test_the_test_suite_runs_pinned():
    """conftest imports gma before numpy, so this process has OpenBLAS's AVX2 kernels where
    the CPU has AVX2 and FMA."""
    if {"avx2", "fma"} <= gma._cpu_flags():
        assert os.environ.get("OPENBLAS_CORETYPE") == "Haswell"
        assert gma.cpu_kernels_pinned()
    assert os.environ.get("OPENBLAS_NUM_THREADS") == "1"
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
