"""Hertz normal contact of identical elastic spheres (standard library and numpy only).

F = n_H * gamma^(3/2), energy = (2/5) n_H gamma^(5/2),
tangent stiffness dF/dgamma = (3/2) n_H gamma^(1/2),
n_H = E sqrt(2 R) / (3 (1 - nu^2)) with gamma the overlap (m).

Sphere-wall contacts: the scene's ``contact.wall_law``.  ``"box"`` is what
YADE's Box walls of the particles' own material do with
Ip2_FrictMat_FrictMat_MindlinPhys (R* = R/2, E* of two equal materials):
exactly the same n_H as sphere-sphere, with gamma = R - (distance from the
centre to the wall plane).  tests/test_hertz.py checks the constant against
the independent route 4/3 E* sqrt(R*).
"""
from __future__ import annotations

import math

import numpy as np

WALL_LAWS = ("box",)


def hertz_constant(young: float, poisson: float, radius: float) -> float:
    """n_H (N / m^1.5) for two identical spheres of radius ``radius`` (m)."""
    return young * math.sqrt(2.0 * radius) / (3.0 * (1.0 - poisson**2))


def wall_constant(young: float, poisson: float, radius: float, wall_law: str = "box") -> float:
    """Hertz constant (N / m^1.5) of a sphere against a wall for ``wall_law``."""
    if wall_law == "box":
        return hertz_constant(young, poisson, radius)
    raise ValueError(f"unknown wall_law {wall_law!r}; allowed: {WALL_LAWS}")


def force(n_h: float, overlap):
    """Normal force (N), zero for overlap <= 0.  Works on floats and numpy arrays."""
    g = np.maximum(overlap, 0.0)
    return n_h * g * np.sqrt(g)


def energy(n_h: float, overlap):
    """Elastic energy (J) stored in a contact: (2/5) n_H gamma^(5/2)."""
    g = np.maximum(overlap, 0.0)
    return 0.4 * n_h * g * g * np.sqrt(g)


def stiffness(n_h: float, overlap):
    """Tangent normal stiffness dF/dgamma (N/m): (3/2) n_H gamma^(1/2)."""
    g = np.maximum(overlap, 0.0)
    return 1.5 * n_h * np.sqrt(g)
