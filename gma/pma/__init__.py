"""gma.pma: the in-house quasi-static particle mechanics engine (numpy + scipy).

kernel    Hertz energy, gradient, sparse Hessian and strain derivatives (pure functions)
minimize  damped Newton on the sparse Hessian with an L-BFGS fallback (no physics)
system    a packing between walls: relax, exact tangent, measurements
driver    the compaction's pieces: budgets, divergence checks, probes, tangent table,
          checkpoints; ``compact`` (``python -m gma.pma compact ...``)
engine    PmaEngine, the engine gma.compaction's driver runs

Cross-check hooks: ``state_from_contacts_npz(path, scene=...)`` and
``evaluate_state(positions, radii, wall_points, wall_normals, law)`` recompute
energies, wall forces and wall stress of any engine's contacts file.
"""
from gma.pma.kernel import Law
from gma.pma.system import System, Tangent, evaluate_state, state_from_contacts_npz

__all__ = ["Law", "System", "Tangent", "evaluate_state", "state_from_contacts_npz", "compact"]


def compact(*args, **kwargs):
    """gma.pma.driver.compact (imported lazily)."""
    from gma.pma.driver import compact as _compact
    return _compact(*args, **kwargs)
