"""What the benchmark scripts share: the CSV writer."""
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
