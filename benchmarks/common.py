"""What the benchmark scripts share: the CSV writer and the split of a compaction path into
its regimes."""
from __future__ import annotations

import csv
from pathlib import Path


def write_csv(path, rows: list[dict], sort_columns: bool = False) -> Path:
    """Write rows (dicts) to a CSV; the columns are the union of the rows' keys, in
    first-seen order (or sorted).  Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cols: list = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    if sort_columns:
        cols = sorted(cols)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)
    return path


# jammed steps counted as the jamming transition, from the first jammed one on
TRANSITION_STEPS = 10


def path_regimes(steps) -> dict:
    """A record's steps.csv (a pandas DataFrame, in step order) split at the first jammed step:
    {'unjammed': the steps before it, 'transition': it and the next TRANSITION_STEPS - 1,
    'after': the rest}, and 'first': its row position (len(steps) where none is jammed).  The
    one split of the benchmarks that report the transition's cost."""
    states = list(steps["state"].astype(str))
    first = states.index("jammed") if "jammed" in states else len(states)
    return {"first": first, "unjammed": steps.iloc[:first],
            "transition": steps.iloc[first:first + TRANSITION_STEPS],
            "after": steps.iloc[first + TRANSITION_STEPS:]}
