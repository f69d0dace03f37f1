"""What YADE's solver settings cost and what they do to C_ij, at one saved jammed state.

    .venv/bin/python benchmarks/study_yade_settings.py --scene runs/bench/small_bench.toml \
        --state runs/bench/small_bench_run/state/step_0002.yade.gz [--out runs/bench/study]

(the state of benchmarks/bench_yade.py's small run is the default).  Runs
yade_scripts/probe.py on the state with the probes 11, 33, 12, 11+33 at
h = 1e-4 (central), once with a tight reference tolerance and once per
variant of one setting (tolerance, damping, affine premap, time-step safety,
check interval), and prints per variant the relaxation steps, seconds, and
the relative error of C11, C33, C66 = q12 / 4 and C13 = (q11+33 - q11 - q33) / 2
(q = (E+ + E- - 2 E0) / (h^2 V)) against the reference.  Then the cost of a
compaction-sized increment (probe 33 at h = 0.005, one-sided, the increment
of the small scene) per damping and premap setting.  Timings on a shared
machine are noisy; the step counts are not.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

PROBES = "11,33,12,11+33"
H = 1e-4
REFERENCE = {"tolerance": 1e-8}
VARIANTS = [
    {"tolerance": 1e-3}, {"tolerance": 1e-4}, {"tolerance": 1e-5}, {"tolerance": 1e-6},
    {"tolerance": 1e-5, "damping": 0.2}, {"tolerance": 1e-5, "damping": 0.7},
    {"tolerance": 1e-5, "damping": 0.9}, {"tolerance": 1e-4, "damping": 0.8},
    {"tolerance": 1e-5, "affine_premap": False},
    {"tolerance": 1e-5, "timestep_safety": 0.5}, {"tolerance": 1e-5, "timestep_safety": 1.0},
    {"tolerance": 1e-5, "check_every": 50},
]
INCREMENT_VARIANTS = [
    {"damping": 0.2}, {"damping": 0.5}, {"damping": 0.7}, {"damping": 0.9},
    {"damping": 0.5, "affine_premap": False}, {"damping": 0.5, "tolerance": 1e-3},
]


def probe(scene, state, out, settings, probes=PROBES, mags=(H,), scheme="central", threads=1):
    cmd = ["yade", f"-j{threads}", "-n", "-x", "yade_scripts/probe.py", "--scene", str(scene),
           "--state", str(state), "--out", str(out), "--probes", probes,
           "--magnitudes", ",".join(map(str, mags)), "--scheme", scheme, "--quiet"]
    for k, v in settings.items():
        cmd += ["--yade", f"{k}={v}"]
    t0 = time.time()
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"study: {' '.join(cmd)} failed:\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")
    d = json.loads(Path(out).read_text())
    d["wall"] = time.time() - t0
    return d


def stiffness(d):
    E0, V = d["base"]["energy"], d["base"]["volume"]
    q = {}
    for name in PROBES.split(","):
        rows = {r["sign"]: r for r in d["rows"] if r["probe"] == name}
        q[name] = (rows[1]["energy"] + rows[-1]["energy"] - 2 * E0) / (H * H * V)
    return {"C11": q["11"], "C33": q["33"], "C66": q["12"] / 4,
            "C13": (q["11+33"] - q["11"] - q["33"]) / 2}


def label(s):
    return ", ".join(f"{k}={v}" for k, v in s.items())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scene", default=str(REPO / "runs/bench/small_bench.toml"))
    p.add_argument("--state", default=str(REPO / "runs/bench/small_bench_run/state/step_0002.yade.gz"))
    p.add_argument("--out", default=str(REPO / "runs/bench/study"))
    p.add_argument("--skip-increments", action="store_true")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ref = probe(args.scene, args.state, out / "ref.json", REFERENCE)
    cref = stiffness(ref)
    steps_ref = sum(r["iterations"] for r in ref["rows"])
    print(f"reference ({label(REFERENCE)}): " + ", ".join(f"{k} = {v:.4e} Pa" for k, v in cref.items())
          + f"; {steps_ref} steps, {ref['seconds']:.1f} s", flush=True)
    print(f"{'variant':42s} {'steps':>7s} {'s':>6s}  " + "  ".join(f"{k:>9s}" for k in cref), flush=True)
    for i, s in enumerate(VARIANTS):
        d = probe(args.scene, args.state, out / f"v{i}.json", s)
        c = stiffness(d)
        steps = sum(r["iterations"] for r in d["rows"])
        nc = sum(1 for r in d["rows"] if r["flag"])
        print(f"{label(s):42s} {steps:7d} {d['seconds']:6.1f}  "
              + "  ".join(f"{(c[k] - cref[k]) / abs(cref[k]):9.1e}" for k in cref)
              + (f"  ({nc} not converged)" if nc else ""), flush=True)
    if not args.skip_increments:
        print("\ncompaction-sized increment (probe 33, h = 0.005, one-sided) from the same state:")
        for i, s in enumerate(INCREMENT_VARIANTS):
            st = {"tolerance": 1e-5, **s}
            d = probe(args.scene, args.state, out / f"inc{i}.json", st, probes="33", mags=(0.005,),
                      scheme="one-sided")
            r = d["rows"][0]
            print(f"  {label(st):42s} {r['iterations']:7d} steps {r['seconds']:6.1f} s  residual "
                  f"{r['residual']:.1e} {r['flag']}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
