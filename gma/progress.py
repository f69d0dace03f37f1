"""Progress lines of long runs (standard library only: both engines use it, YADE's too)."""
from __future__ import annotations


def format_duration(seconds: float) -> str:
    """'42 s', '3.5 min' or '2.1 h': the unit a person reads a remaining time in."""
    s = max(0.0, float(seconds))
    if s < 90:
        return f"{s:.0f} s"
    if s < 5400:
        return f"{s / 60:.1f} min"
    return f"{s / 3600:.1f} h"
