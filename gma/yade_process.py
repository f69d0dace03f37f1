"""The command line of every yade process started from outside YADE (the compaction, probe
tasks, the studies' probes): ``yade -n -x [-jT] yade_scripts/<script> ARGS``.

Standard library only: gma.parallel builds probe tasks' commands in YADE's own python too.
"""
from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SCRIPTS = REPO / "yade_scripts"
COMPACT = "compact.py"
PROBE = "probe.py"


def yade_command(script: str, args=(), threads: int | None = None,
                 yade: str = "yade") -> list[str]:
    """The command running ``yade_scripts/<script>`` with ``args`` in a batch yade (``-n -x``,
    no GUI, exit at the end) with ``threads`` OpenMP threads (None: YADE's default)."""
    jobs = [f"-j{int(threads)}"] if threads else []
    return [yade, "-n", "-x", *jobs, str(SCRIPTS / script), *(str(a) for a in args)]


def run_logged(cmd: list[str], log, cwd=REPO, keep: int = 40) -> tuple[int, str]:
    """Run ``cmd`` with its output (stdout and stderr, merged) passed line by line to ``log``
    as it comes, so a long yade run shows its progress; returns the exit code and the last
    ``keep`` lines (for the error message when it fails)."""
    import os
    import subprocess
    from collections import deque

    tail: deque[str] = deque(maxlen=keep)
    with subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          text=True, bufsize=1,
                          env=dict(os.environ, PYTHONUNBUFFERED="1")) as proc:
        for line in proc.stdout:
            line = line.rstrip("\n")
            tail.append(line)
            log(line)
    return proc.returncode, "\n".join(tail)
