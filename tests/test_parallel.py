"""Parallel probe relaxations (gma.parallel): serial, local pool and Dask give the same record.

* the executors return results in task order whatever order tasks finish in, and run a
  task again when its worker process dies (the GMA_PARALLEL_KILL_FIRST hook SIGKILLs the
  worker on a task's first attempt);
* gma.pma on a short tiny variant: serial, local pool (one worker killed) and a Dask
  LocalCluster (one worker killed) write the same probes.csv and steps.csv;
* an unreachable scheduler is an error before any work (pma CLI and YADE's compact.py);
* YADE: the serial loop and the local pool of yade processes (one killed) write the same
  record on a tiny variant with one probe point.
"""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest

from gma import parallel
from gma import scene as scene_mod
from gma.shearmodes import scene_toml

from conftest import REPO, SCENES, require_yade

# Two relaxations of the same probe from the same equilibrium, converged to the scene's
# residual tolerance along different paths (a reused or a recomputed factorisation), agree
# in energy far better than this fraction of the probe's energy change E - E0 (measured:
# 1e-10 for pma); a run that mixed up rows or probe points is off by O(1).
SAME_ENERGY_TOL = 1e-6


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --------------------------------------------------------------------------
# the executors

@pytest.mark.parametrize("kind", ["serial", "local"])
def test_results_in_task_order(kind):
    tasks = [{"key": f"t{i}", "x": i, "sleep": 0.3 * (3 - i)} for i in range(4)]
    with parallel.make_executor(kind, workers=2) as ex:
        out = ex.map(parallel.selftest_task, tasks)
    assert [x for x, _ in out] == [0, 1, 2, 3]
    if kind == "local":
        assert os.getpid() not in {pid for _, pid in out}


def test_local_killed_worker_task_is_retried(tmp_path, monkeypatch):
    monkeypatch.setenv(parallel.KILL_ENV, str(tmp_path))
    monkeypatch.setenv(parallel.KILL_MATCH_ENV, "t2")
    tasks = [{"key": f"t{i}", "x": i, "sleep": 0.2} for i in range(4)]
    with parallel.make_executor("local", workers=2) as ex:
        out = ex.map(parallel.selftest_task, tasks)
        attempts = dict(ex.attempts)
    assert [x for x, _ in out] == [0, 1, 2, 3]
    assert (tmp_path / "t2.killed").exists()
    assert attempts["t2"] == 2 and attempts["t0"] == attempts["t1"] == attempts["t3"] == 1


def test_task_exception_is_not_retried():
    with parallel.make_executor("local", workers=2) as ex:
        with pytest.raises(parallel.TaskError, match="t1 fails on purpose"):
            ex.map(parallel.selftest_task, [{"key": "t0", "x": 0}, {"key": "t1", "x": 1,
                                                                        "fail": True}])
        assert ex.attempts["t1"] == 1


def test_bad_executor_arguments():
    with pytest.raises(parallel.ExecutorError, match="choose one of"):
        parallel.make_executor("mpi")
    with pytest.raises(parallel.ExecutorError, match="only used with executor 'dask'"):
        parallel.make_executor("local", scheduler="tcp://127.0.0.1:1")


def test_unreachable_scheduler_is_a_clear_error_before_work(tmp_path, tiny_packing):
    addr = f"tcp://127.0.0.1:{_free_port()}"
    t0 = time.time()
    with pytest.raises(parallel.ExecutorError, match="cannot reach the Dask scheduler at") as e:
        parallel.make_executor("dask", scheduler=addr, timeout=2)
    assert addr in str(e.value) and time.time() - t0 < 20
    # the pma command line: exit 2, nothing written
    pk = tmp_path / "packing.npz"
    tiny_packing.save(pk)
    out = tmp_path / "pma"
    r = subprocess.run([sys.executable, "-m", "gma.pma", "compact", str(SCENES / "tiny.toml"),
                        "--packing", str(pk), "--out", str(out), "--executor", "dask",
                        "--scheduler", addr], cwd=REPO, capture_output=True, text=True,
                       timeout=120, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert r.returncode == 2, r.stderr
    assert "cannot reach the Dask scheduler" in r.stderr and addr in r.stderr
    assert not out.exists()


# --------------------------------------------------------------------------
# gma.pma: the same record from serial, local and Dask

def _short_tiny(tmp_path, name="partiny", **probes):
    sc = scene_mod.load(SCENES / "tiny.toml").with_changes(
        scene={"name": name}, loading={"final_eps33": 0.25, "probe_eps33": [0.25]},
        probes=probes or {})
    path = tmp_path / f"{name}.toml"
    path.write_text(scene_toml(sc))
    return scene_mod.load(path)


def _same_record(a, b):
    pa, pb = pd.read_csv(a / "probes.csv"), pd.read_csv(b / "probes.csv")
    assert list(zip(pa.step, pa.probe, pa.sign)) == list(zip(pb.step, pb.probe, pb.sign))
    sa, sb = pd.read_csv(a / "steps.csv"), pd.read_csv(b / "steps.csv")
    assert list(sa.step) == list(sb.step)
    np.testing.assert_allclose(sb.energy, sa.energy, rtol=1e-12)
    E0 = sa.set_index("step").loc[pa.step, "energy"].to_numpy()
    dE = np.abs(pa.energy.to_numpy() - E0)
    assert np.all(np.abs(pb.energy - pa.energy) <= SAME_ENERGY_TOL * dE + 1e-12 * E0)
    assert [str(x) if x == x else "" for x in pa.flag] == [str(x) if x == x else "" for x in pb.flag]


@pytest.mark.slow
def test_pma_serial_local_dask_same_record(tmp_path, monkeypatch, tiny_packing):
    from gma.pma import driver
    sc = _short_tiny(tmp_path)
    pk = tmp_path / "packing.npz"
    tiny_packing.save(pk)
    quiet = lambda line: None  # noqa: E731
    driver.compact(sc, pk, tmp_path / "serial", log=quiet)
    kill = tmp_path / "killed"
    kill.mkdir()
    monkeypatch.setenv(parallel.KILL_ENV, str(kill))
    monkeypatch.setenv(parallel.KILL_MATCH_ENV, "11+22-1")
    with parallel.make_executor("local", workers=2) as ex:
        driver.compact(sc, pk, tmp_path / "local", log=quiet, executor=ex)
        assert ex.attempts["pma-step0025-11+22-1"] == 2
    assert (kill / "pma-step0025-11+22-1.killed").exists()
    _same_record(tmp_path / "serial", tmp_path / "local")
    # Dask: a LocalCluster of two worker processes, one of which dies on the same task
    (kill / "pma-step0025-11+22-1.killed").unlink()
    from distributed import LocalCluster
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        with parallel.make_executor("dask", scheduler=cluster.scheduler_address) as ex:
            assert ex.workers == 2
            driver.compact(sc, pk, tmp_path / "dask", log=quiet, executor=ex)
    assert (kill / "pma-step0025-11+22-1.killed").exists()
    _same_record(tmp_path / "serial", tmp_path / "dask")


# --------------------------------------------------------------------------
# YADE: the serial loop and a local pool of yade processes

def _yade(args, **kw):
    return subprocess.Popen(["yade", "-n", "-x", "-j1", str(REPO / "yade_scripts" / "compact.py")]
                            + [str(a) for a in args], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, **kw)


@pytest.mark.yade
@pytest.mark.slow
def test_yade_serial_and_local_pool_same_record(tmp_path, tiny_packing):
    require_yade()
    sc = scene_mod.load(SCENES / "tiny.toml").with_changes(
        scene={"name": "partiny"}, loading={"final_eps33": 0.20, "increment": 0.02,
                                            "probe_eps33": [0.20]},
        probes={"set": "normal6", "scheme": "one-sided"})
    scene = tmp_path / "partiny.toml"
    scene.write_text(scene_toml(sc))
    pk = tmp_path / "packing.npz"
    tiny_packing.save(pk)
    kill = tmp_path / "killed"
    kill.mkdir()
    env = dict(os.environ, **{parallel.KILL_ENV: str(kill), parallel.KILL_MATCH_ENV: "-22+1"})
    a = _yade(["--scene", scene, "--packing", pk, "--out", tmp_path / "serial"])
    b = _yade(["--scene", scene, "--packing", pk, "--out", tmp_path / "local",
               "--probe-executor", "local", "--probe-workers", "2"], env=env)
    out_a, _ = a.communicate(timeout=600)
    out_b, _ = b.communicate(timeout=600)
    assert a.returncode == 0, out_a[-3000:]
    assert b.returncode == 0, out_b[-3000:]
    assert (kill / "yade-step0010-22+1.killed").exists()
    assert "as local tasks" in out_b
    _same_record(tmp_path / "serial", tmp_path / "local")
    # fixed work from a checkpoint (make bench's paper-scale pool timing): the [yade]
    # overrides reach probe.py, which then stops at exactly that many DEM steps
    ck = tmp_path / "serial" / "state" / "step_0010.yade.gz"
    task = parallel.yade_probe_tasks(scene, ck, 10, ["11"], "one-sided",
                                     overrides={"tolerance": 1e-14, "max_steps": 40,
                                                "check_every": 20})[0]
    row = parallel.yade_probe_task(task)
    assert row["flag"] == "not_converged"
    assert 40 <= row["iterations"] <= 43        # the steps plus its measure steps


@pytest.mark.yade
def test_yade_unreachable_scheduler_before_work(tmp_path, tiny_packing):
    require_yade()
    pk = tmp_path / "packing.npz"
    tiny_packing.save(pk)
    addr = f"tcp://127.0.0.1:{_free_port()}"
    p = _yade(["--scene", SCENES / "tiny.toml", "--packing", pk, "--out", tmp_path / "yade",
               "--probe-executor", "dask", "--scheduler", addr,
               "--probe-python", sys.executable])
    out, _ = p.communicate(timeout=300)
    assert p.returncode == 2, out[-2000:]
    assert "cannot reach the Dask scheduler" in out and addr in out
    assert not (tmp_path / "yade" / "steps.csv").exists()
