"""Independent tasks (the probe relaxations of a probe point) on a pool or a Dask cluster.

    make_executor(kind='serial'|'local'|'dask', workers=None, scheduler=None, threads=False)

returns an :class:`Executor` whose ``map(fn, tasks)`` runs ``fn(task)`` for
each task and returns the results **in task order**, whatever order they
finish in.  ``fn`` must be a module-level function (it is pickled) and the
tasks picklable (dicts of numbers, strings, numpy arrays).

serial  in this process, one after the other (the reference).
local   ``workers`` slots (default: all cores, ``os.cpu_count()``).  With
        ``threads=False`` each slot owns one worker process (a
        one-process ``concurrent.futures.ProcessPoolExecutor``, started with
        'spawn': fork-safe, ``OMP_NUM_THREADS=1``); with ``threads=True`` a
        slot is a thread of this process, for tasks that spend their time in
        a subprocess of their own (a ``yade`` run).  A worker process that
        dies (SIGKILL, out of memory) breaks only its own slot: its task is
        run again on a fresh process, the other slots carry on.  Standard
        library only, so YADE's python can use it (yade_scripts/compact.py).
dask    a ``dask.distributed`` cluster: ``scheduler='tcp://host:port'``, or a
        LocalCluster of ``workers`` single-threaded processes when no address
        is given.  Dask is imported only here (pip extra ``parallel``).  The
        scheduler is contacted when the executor is made, so an unreachable
        address raises :class:`ExecutorError` before any work starts.  The
        scheduler reschedules the tasks of a worker that dies (its other work
        is not lost); a task that loses its subprocess raises TaskLost and is
        retried (``retries``).  Workers must import this package (same venv)
        and, for YADE tasks, see the scene and checkpoint files at the same
        paths (a shared file system) and have ``yade`` on PATH.

Retries: a task is attempted at most ``1 + retries`` times (default
``retries=2``) when its worker dies or it raises :class:`TaskLost`; any other
exception of ``fn`` is not retried (a divergence would only repeat) and is
raised by ``map`` as :class:`TaskError` naming the task.

Task functions here:

yade_probe_task   one YADE probe relaxation (one perturbation, one sign) from
                  a checkpoint: runs ``yade -n -x -jT yade_scripts/probe.py
                  --probes NAME --sign S`` and returns its probes.csv row.
``gma.pma.driver.probe_task`` is the in-house engine's.

Command line (venv side; yade_scripts/compact.py calls it for EXECUTOR=dask)::

    python -m gma.parallel check --scheduler tcp://host:port
    python -m gma.parallel yade-probes --tasks tasks.json --out rows.json \
        [--executor dask|local|serial] [--workers N] [--scheduler ADDR]

Testing hook: with ``GMA_PARALLEL_KILL_FIRST=<dir>`` in the environment the
first attempt of every task dies (the worker process SIGKILLs itself, a YADE
task's subprocess is SIGKILLed); a marker file per task in <dir> makes the
retry run normally; ``GMA_PARALLEL_KILL_MATCH=<text>`` limits that to the tasks whose
key contains <text>.
"""
from __future__ import annotations

import concurrent.futures as cf
import hashlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path

from gma.yade_process import PROBE, yade_command

REPO = Path(__file__).resolve().parent.parent
KINDS = ("serial", "local", "dask")
DEFAULT_RETRIES = 2
# Seconds to wait for a Dask scheduler before giving up (make_executor).
CONNECT_TIMEOUT = 10.0
KILL_ENV = "GMA_PARALLEL_KILL_FIRST"
KILL_MATCH_ENV = "GMA_PARALLEL_KILL_MATCH"
# Environment of worker processes: one BLAS/OpenMP thread each (the pool is the parallelism).
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


class ExecutorError(RuntimeError):
    """The executor cannot be made (bad kind, unreachable scheduler, dask missing)."""


class TaskError(RuntimeError):
    """A task failed (its exception, or its worker died on every attempt)."""


class TaskLost(RuntimeError):
    """The task's worker (process or subprocess) died: retry it elsewhere."""


def default_workers() -> int:
    return max(1, os.cpu_count() or 1)


def task_key(task) -> str:
    """A short stable name of a task (for logs and the kill hook)."""
    if isinstance(task, dict) and "key" in task:
        return str(task["key"])
    return hashlib.sha1(repr(task).encode()).hexdigest()[:12]


def _first_attempt_dies(task) -> bool:
    """Testing hook (module docstring): True the first time a task is seen."""
    d = os.environ.get(KILL_ENV)
    if not d or os.environ.get(KILL_MATCH_ENV, "") not in task_key(task):
        return False
    marker = Path(d) / (task_key(task).replace("/", "_") + ".killed")
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return False
    os.close(fd)
    return True


def _in_worker(fn, task):
    """Run in a worker process: apply the kill hook, then fn(task)."""
    if _first_attempt_dies(task):
        os.kill(os.getpid(), signal.SIGKILL)
    return fn(task)


def _worker_init():
    os.environ.update(WORKER_ENV)


class Executor:
    """``map(fn, tasks)`` -> results in task order; ``close()`` (or ``with``)."""

    kind = "serial"

    def __init__(self, workers: int = 1, retries: int = DEFAULT_RETRIES):
        self.workers = workers
        self.retries = retries
        self.attempts: dict[str, int] = {}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        pass

    def describe(self) -> str:
        return f"{self.kind} ({self.workers} worker{'s' if self.workers != 1 else ''})"

    def map(self, fn, tasks) -> list:
        out = []
        for t in tasks:
            try:
                out.append(fn(t))
            except TaskLost as exc:
                out.append(self._retry_serial(fn, t, exc))
            except Exception as exc:
                raise TaskError(f"task {task_key(t)} failed: {exc}") from exc
        return out

    def _retry_serial(self, fn, t, exc):
        for _ in range(self.retries):
            try:
                return fn(t)
            except TaskLost as e:
                exc = e
        raise TaskError(f"task {task_key(t)}: lost {1 + self.retries} times ({exc})")


class LocalExecutor(Executor):
    kind = "local"

    def __init__(self, workers=None, retries=DEFAULT_RETRIES, threads=False):
        super().__init__(workers or default_workers(), retries)
        self.threads = threads
        self._slots = cf.ThreadPoolExecutor(self.workers, thread_name_prefix="gma-slot")
        self._local = threading.local()
        self._pools = []
        self._lock = threading.Lock()
        self._ctx = None
        if not threads:
            import multiprocessing as mp
            self._ctx = mp.get_context("spawn")

    def describe(self) -> str:
        return (f"local pool of {self.workers} {'threads' if self.threads else 'processes'}")

    def _pool(self, fresh=False):
        pool = getattr(self._local, "pool", None)
        if pool is None or fresh:
            if pool is not None:
                pool.shutdown(wait=False, cancel_futures=True)
            pool = cf.ProcessPoolExecutor(1, mp_context=self._ctx, initializer=_worker_init)
            with self._lock:
                self._pools.append(pool)
            self._local.pool = pool
        return pool

    def _submit(self, pool, fn, task):
        # the worker process starts here: it inherits WORKER_ENV (one BLAS thread) from the
        # environment at this moment, before it imports numpy
        with self._lock:
            saved = {k: os.environ.get(k) for k in WORKER_ENV}
            os.environ.update(WORKER_ENV)
            try:
                return pool.submit(_in_worker, fn, task)
            finally:
                for k, v in saved.items():
                    if v is None:
                        os.environ.pop(k, None)
                    else:
                        os.environ[k] = v

    def _run(self, fn, task):
        lost = None
        for attempt in range(1 + self.retries):
            self.attempts[task_key(task)] = attempt + 1
            try:
                if self.threads:
                    if _first_attempt_dies(task) and isinstance(task, dict):
                        task = {**task, "_kill": True}
                    return fn(task)
                pool = self._pool(fresh=attempt > 0 and lost is not None)
                return self._submit(pool, fn, task).result()
            except cf.BrokenExecutor as exc:  # BrokenProcessPool: the worker process died
                lost = exc
            except TaskLost as exc:
                lost = exc
                if isinstance(task, dict):
                    task = {k: v for k, v in task.items() if k != "_kill"}
        raise TaskLost(f"task {task_key(task)}: its worker died {1 + self.retries} times "
                       f"(last: {lost})")

    def map(self, fn, tasks) -> list:
        futures = [self._slots.submit(self._run, fn, t) for t in tasks]
        out = []
        try:
            for t, f in zip(tasks, futures):
                try:
                    out.append(f.result())
                except Exception as exc:
                    raise TaskError(f"task {task_key(t)} failed: {exc}") from exc
        except BaseException:
            for f in futures:
                f.cancel()
            raise
        return out

    def close(self) -> None:
        self._slots.shutdown(wait=True, cancel_futures=True)
        for p in self._pools:
            p.shutdown(wait=True, cancel_futures=True)
        self._pools = []


class _Failure:
    """A task's own exception, carried back from a Dask worker as a value (not retried)."""

    def __init__(self, exc):
        self.text = f"{type(exc).__name__}: {exc}"
        self.tb = traceback.format_exc()


def _dask_call(fn, task):
    """Run on a Dask worker: TaskLost propagates (Dask retries it); others come back as values."""
    if _first_attempt_dies(task):
        if isinstance(task, dict) and task.get("_subprocess"):
            task = {**task, "_kill": True}
        else:
            os.kill(os.getpid(), signal.SIGKILL)
    try:
        return fn(task)
    except TaskLost:
        raise
    except Exception as exc:
        return _Failure(exc)


class DaskExecutor(Executor):
    kind = "dask"

    def __init__(self, workers=None, scheduler=None, retries=DEFAULT_RETRIES,
                 timeout=CONNECT_TIMEOUT):
        super().__init__(workers or default_workers(), retries)
        try:
            import dask  # noqa: F401
            from distributed import Client, LocalCluster
        except ImportError as exc:
            raise ExecutorError(f"EXECUTOR=dask needs dask and distributed in this python "
                                f"({sys.executable}): pip install -e '.[parallel]' ({exc})") from None
        self.cluster = None
        self.scheduler = scheduler
        if scheduler:
            try:
                self.client = Client(scheduler, timeout=timeout)
            except (OSError, TimeoutError, ValueError) as exc:
                raise ExecutorError(
                    f"cannot reach the Dask scheduler at {scheduler!r} within {timeout:g} s "
                    f"({type(exc).__name__}: {exc}); start one (`dask scheduler` and "
                    f"`dask worker {scheduler}`), fix SCHEDULER=tcp://host:port, or use "
                    f"EXECUTOR=local; nothing was run") from None
        else:
            os.environ.update(WORKER_ENV)
            self.cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1,
                                        processes=True, dashboard_address=None)
            self.client = Client(self.cluster)
            self.scheduler = self.cluster.scheduler_address
        n = len(self.client.scheduler_info().get("workers", {}))
        self.workers = n or self.workers

    def describe(self) -> str:
        return f"Dask cluster at {self.scheduler} ({self.workers} workers)"

    def map(self, fn, tasks) -> list:
        futures = [self.client.submit(_dask_call, fn, t, key=f"gma-{task_key(t)}-{time.time_ns()}",
                                      retries=self.retries, pure=False) for t in tasks]
        out = []
        try:
            for t, f in zip(tasks, futures):
                try:
                    r = f.result()
                except Exception as exc:  # KilledWorker, TaskLost after the retries
                    raise TaskError(f"task {task_key(t)} failed on the cluster: "
                                    f"{type(exc).__name__}: {exc}") from exc
                if isinstance(r, _Failure):
                    raise TaskError(f"task {task_key(t)} failed: {r.text}\n{r.tb}")
                out.append(r)
        except BaseException:
            for f in futures:
                f.cancel()
            raise
        return out

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def make_executor(kind: str = "local", workers=None, scheduler=None, threads: bool = False,
                  retries: int = DEFAULT_RETRIES, timeout: float = CONNECT_TIMEOUT) -> Executor:
    """An executor of the given kind (module docstring).  Raises ExecutorError."""
    kind = (kind or "local").lower()
    if kind not in KINDS:
        raise ExecutorError(f"executor {kind!r}: choose one of {', '.join(KINDS)}")
    if workers is not None:
        workers = int(workers)
        if workers < 1:
            raise ExecutorError(f"workers = {workers}: need at least 1")
    if scheduler and kind != "dask":
        raise ExecutorError(f"a scheduler address ({scheduler}) is only used with executor "
                            f"'dask', not {kind!r}")
    if kind == "serial":
        return Executor(1, retries)
    if kind == "local":
        return LocalExecutor(workers, retries, threads)
    return DaskExecutor(workers, scheduler, retries, timeout)


def from_env(workers=None, scheduler=None, kind=None, **kw) -> Executor:
    """make_executor from EXECUTOR, WORKERS, SCHEDULER (arguments win when given)."""
    kind = kind or os.environ.get("EXECUTOR") or "serial"
    workers = workers or os.environ.get("WORKERS") or None
    scheduler = scheduler or os.environ.get("SCHEDULER") or None
    return make_executor(kind, workers, scheduler, **kw)


# --------------------------------------------------------------------------
# YADE probe tasks (standard library only: this runs inside YADE's python too)

def yade_probe_tasks(scene_path, checkpoint, step: int, names, scheme: str, threads: int = 1,
                     yade: str = "yade", overrides: dict | None = None) -> list[dict]:
    """One task per (perturbation, sign) of a probe point, in the record's row order.
    ``overrides``: [yade] settings for probe.py's --yade key=value (e.g. a fixed number of
    DEM steps for timing: {'tolerance': 1e-12, 'max_steps': 1000})."""
    # imported here: the module itself stays standard library only
    from gma.conventions import probe_signs

    signs = probe_signs(scheme)
    extra = [f"{k}={v}" for k, v in (overrides or {}).items()]
    return [{"key": f"yade-step{step:04d}-{n}{s:+d}", "engine": "yade", "_subprocess": True,
             "scene": os.path.abspath(os.fspath(scene_path)),
             "state": os.path.abspath(os.fspath(checkpoint)), "step": int(step), "probe": n,
             "sign": int(s), "threads": int(threads), "yade": yade, "overrides": extra}
            for n in names for s in signs]


def yade_probe_task(task: dict) -> dict:
    """Run one YADE probe relaxation in its own yade process; its probes.csv row (a dict).

    A yade killed by a signal raises TaskLost (retried); any other failure
    raises RuntimeError with the end of its output.
    """
    with tempfile.TemporaryDirectory(prefix="gma-probe-") as tmp:
        out = os.path.join(tmp, "probe.json")
        cmd = yade_command(PROBE, ["--scene", task["scene"], "--state", task["state"],
                                   "--probes", task["probe"], "--sign", task["sign"],
                                   "--out", out, "--quiet"],
                           threads=int(task.get("threads", 1)), yade=task.get("yade", "yade"))
        for kv in task.get("overrides", ()):
            cmd += ["--yade", kv]
        env = dict(os.environ, **WORKER_ENV)
        env.pop("GMA_YADE_REEXEC", None)
        log = open(os.path.join(tmp, "log"), "w+")
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env=env, cwd=str(REPO))
        if task.get("_kill"):
            time.sleep(0.5)
            proc.send_signal(signal.SIGKILL)
        rc = proc.wait()
        log.seek(0)
        text = log.read()
        log.close()
        if rc < 0:
            raise TaskLost(f"yade ({task['probe']} {task['sign']:+d}, step {task['step']}) "
                           f"was killed by signal {-rc}")
        if rc != 0:
            tail = "\n".join(text.strip().splitlines()[-8:])
            raise RuntimeError(f"yade probe {task['probe']} {task['sign']:+d} of {task['state']} "
                               f"exited with {rc}:\n{tail}")
        with open(out) as fh:
            rows = json.load(fh)["rows"]
    if len(rows) != 1:
        raise RuntimeError(f"probe.py returned {len(rows)} rows for one probe")
    row = rows[0]
    row["step"] = int(task["step"])
    return row


def selftest_task(task: dict):
    """A cheap task for the tests: sleeps task['sleep'] s, returns (task['x'], pid)."""
    time.sleep(float(task.get("sleep", 0.0)))
    if task.get("fail"):
        raise ValueError(f"task {task_key(task)} fails on purpose")
    return task["x"], os.getpid()


def _cli(argv=None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog="python -m gma.parallel", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("check", help="connect to a scheduler (exit 2 with the reason if it fails)")
    c.add_argument("--scheduler", default=None)
    c.add_argument("--executor", default="dask")
    c.add_argument("--workers", type=int, default=None)
    c.add_argument("--timeout", type=float, default=CONNECT_TIMEOUT)
    y = sub.add_parser("yade-probes", help="run YADE probe tasks (JSON list) and write their rows")
    y.add_argument("--tasks", required=True)
    y.add_argument("--out", required=True)
    y.add_argument("--executor", default="dask")
    y.add_argument("--workers", type=int, default=None)
    y.add_argument("--scheduler", default=None)
    y.add_argument("--timeout", type=float, default=CONNECT_TIMEOUT)
    a = ap.parse_args(argv)
    try:
        ex = make_executor(a.executor, a.workers, a.scheduler, threads=True, timeout=a.timeout)
    except ExecutorError as exc:
        print(f"gma.parallel: error: {exc}", file=sys.stderr, flush=True)
        return 2
    with ex:
        if a.cmd == "check":
            print(f"gma.parallel: {ex.describe()} reachable", flush=True)
            return 0
        tasks = json.loads(Path(a.tasks).read_text())
        try:
            rows = ex.map(yade_probe_task, tasks)
        except TaskError as exc:
            print(f"gma.parallel: error: {exc}", file=sys.stderr, flush=True)
            return 3
    tmp = a.out + ".tmp"
    Path(tmp).write_text(json.dumps(rows))
    os.replace(tmp, a.out)
    return 0


if __name__ == "__main__":
    sys.exit(_cli())
