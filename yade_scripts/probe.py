"""Probe one saved YADE state again, with other magnitudes or solver settings (tests, cost study).

    yade -n -x yade_scripts/probe.py --scene scenes/<s>.toml \
        --state runs/<s>/yade/state/step_NNNN.yade.gz --out probes.json \
        [--probes 33,11+22] [--magnitudes 1e-5,1e-4,1e-3] [--scheme central|one-sided] \
        [--sign 1|-1] [--yade tolerance=1e-7 --yade damping=0.3 ...]

Loads the checkpoint (a state written by compact.py), measures the base
state, then runs yadelib.run_probes for each magnitude exactly as compact.py
does at a probe point (same relaxation, same rows).  ``--yade key=value``
overrides a ``[yade]`` setting of the scene (the checkpoint's own damping and
time-step safety are replaced by the scene's).  Writes JSON: the base state
(energy J, volume m^3, wall stress Pa, residual), the rows, the settings and
the seconds spent.  Nothing is written to the run record.

``--probes NAME --sign S`` is one independent probe task of a probe point
(gma.parallel.yade_probe_task, what compact.py's parallel probes run): its one
row equals the row compact.py's serial loop writes for that probe.
"""
import argparse
import json
import os
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(sys.argv[0])))
if REPO not in sys.path:
    sys.path.insert(0, REPO)


def _value(text):
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    return text


def main(argv):
    p = argparse.ArgumentParser(prog="yade -n -x yade_scripts/probe.py")
    p.add_argument("--scene", required=True)
    p.add_argument("--state", required=True, help="checkpoint state/step_NNNN.yade.gz")
    p.add_argument("--out", required=True, help="JSON file to write")
    p.add_argument("--probes", default="", help="comma-separated probe names (default: the whole set)")
    p.add_argument("--magnitudes", default="", help="comma-separated h (default: the scene's)")
    p.add_argument("--scheme", default="", help="central or one-sided (default: the scene's)")
    p.add_argument("--shear-mode", default="", help="tilt or slide (default: the scene's)")
    p.add_argument("--sign", type=int, choices=(1, -1), default=None,
                   help="only this side of each perturbation (default: the scheme's signs)")
    p.add_argument("--yade", action="append", default=[], metavar="KEY=VALUE",
                   help="override a [yade] setting of the scene")
    p.add_argument("--rate-steps", type=int, default=0,
                   help="also time this many plain DEM steps on the base state (steps/s)")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)

    from gma import scene as scene_mod
    from gma.conventions import PROBE_SETS
    from yade_scripts import yadelib

    try:
        sc = scene_mod.load(args.scene)
        over = {}
        for kv in args.yade:
            k, _, v = kv.partition("=")
            over[k.strip()] = _value(v.strip())
        if over:
            sc = sc.with_changes(yade=over)
        yadelib.check_supported(sc)
    except (scene_mod.SceneError, yadelib.UnsupportedEffect) as exc:
        print(f"probe.py: error: {exc}", file=sys.stderr, flush=True)
        raise SystemExit(2)
    pset = dict(PROBE_SETS[sc.probes.set])
    names = [n for n in args.probes.split(",") if n] or list(pset)
    for n in names:
        if n not in pset:
            print(f"probe.py: error: probe {n!r} not in set {sc.probes.set!r} ({', '.join(pset)})",
                  file=sys.stderr)
            raise SystemExit(2)
    mags = [float(m) for m in args.magnitudes.split(",") if m] or [sc.probes.magnitude]
    scheme = args.scheme or sc.probes.scheme
    shear_mode = args.shear_mode or sc.probes.shear_mode

    t0 = time.time()
    sim = yadelib.make_sim(sc)
    sim.load(args.state)
    base = sim.state(step=False)
    out = {"state": args.state, "scene": sc.to_dict(), "scheme": scheme, "shear_mode": shear_mode,
           "base": {"energy": base.energy, "energy_pp": base.q["energy_pp"],
                    "energy_pw": base.q["energy_pw"], "volume": base.q["volume"],
                    "sigma": base.q["sigma"].tolist(), "residual": base.residual,
                    "law_energy": sim.law_energy(), "n_contacts": base.q["n_contacts"],
                    "n_wall_contacts": base.q["n_wall_contacts"]},
           "rows": []}
    step = int(os.path.basename(args.state).split("_")[1].split(".")[0]) \
        if os.path.basename(args.state).startswith("step_") else -1
    for h in mags:
        rows = yadelib.run_probes(sim, args.state, step, [(n, pset[n]) for n in names], h, scheme,
                                  shear_mode, f"h = {h:g}",
                                  progress=None if args.quiet else (lambda m: print(m, flush=True)),
                                  signs=(args.sign,) if args.sign else None)
        out["rows"] += rows
    if args.rate_steps:
        sim.load(args.state)
        t1 = time.time()
        O.run(args.rate_steps, True)
        out["dem_steps_per_second"] = args.rate_steps / (time.time() - t1)
    out["seconds"] = time.time() - t0
    tmp = args.out + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(out, fh, indent=1)
    os.replace(tmp, args.out)
    print(f"probe.py: {len(out['rows'])} probes in {out['seconds']:.1f} s -> {args.out}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
