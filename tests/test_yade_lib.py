"""The pure-numpy half of yade_scripts/yadelib.py (no YADE needed): walls, maps, measurements, checks."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from gma import geometry, hertz
from gma.conventions import affine_map, strain_tensor
from yade_scripts import yadelib

R = 250e-6
E, NU = 7e9, 0.30


def _rotate(axis, angle, v):
    """Rodrigues' rotation of v about the unit axis by angle."""
    axis = np.asarray(axis, float)
    v = np.asarray(v, float)
    return (v * math.cos(angle) + np.cross(axis, v) * math.sin(angle)
            + axis * (axis @ v) * (1 - math.cos(angle)))


@pytest.mark.parametrize("de", [
    np.zeros(6),
    np.array([0, 0, 1e-2, 0, 0, 0]),
    np.array([0, 0, 0, 1e-3, 0, 0]),
    np.array([1e-3, -2e-3, 5e-4, 3e-4, -7e-4, 2e-4]),
])
def test_wall_layout_puts_inner_faces_on_the_box_faces(de):
    """Each Box's inner face contains the face centre and its normal is the face's inward normal."""
    A0 = np.diag([10 * R, 11 * R, 12 * R])
    c = np.array([5 * R, 5.5 * R, 6 * R])
    A = affine_map(strain_tensor(de)) @ A0
    t = yadelib.wall_thickness(R)
    points, normals = geometry.walls(A, c)
    for k, w in enumerate(yadelib.wall_layout(A, c, t)):
        a = k // 2
        e = np.zeros(3)
        e[a] = 1.0 if k % 2 == 0 else -1.0
        n = _rotate(w["axis"], w["angle"], e)
        np.testing.assert_allclose(n, normals[k], atol=1e-14)
        # inner face centre = box centre + half-thickness along the rotated inward normal
        np.testing.assert_allclose(w["centre"] + 0.5 * t * n, points[k], atol=1e-18)
        assert w["half_extents"][a] == pytest.approx(t / 2)
        others = [b for b in range(3) if b != a]
        for b in others:
            assert w["half_extents"][b] > 0.5 * np.linalg.norm(A[:, b])


def test_box_map_maps_compaction_boxes_and_fixes_the_bottom():
    box0 = (10 * R, 10 * R, 12 * R)
    A0, c0 = geometry.compaction_box(box0, 0.0)
    A1, c1 = geometry.compaction_box(box0, 0.05)
    x = np.array([[1 * R, 2 * R, 0.0], [3 * R, 4 * R, 12 * R], [5 * R, 5 * R, 6 * R]])
    y = yadelib.box_map(A0, c0, A1, c1, x)
    np.testing.assert_allclose(y[:, :2], x[:, :2], rtol=1e-14)
    np.testing.assert_allclose(y[:, 2], x[:, 2] * 0.95, atol=1e-18)


def _two_sphere_raw(n, overlap_pp, overlap_wall, x):
    """Raw YADE-style contacts: spheres 0-1 and sphere 0 against the z- wall (body n + 4)."""
    d = x[1] - x[0]
    return {"id1": np.array([0, n + 4]), "id2": np.array([1, 0]),
            "pen": np.array([overlap_pp, overlap_wall]),
            "kno": np.full(2, hertz.hertz_constant(E, NU, R)),
            "normal": np.array([d / np.linalg.norm(d), [0.0, 0.0, 1.0]])}


def test_measure_converts_yade_contacts_to_the_record_convention():
    n = 2
    A, c = geometry.compaction_box((10 * R, 10 * R, 10 * R), 0.0)
    g_pp, g_w = 1e-3 * R, 2e-3 * R
    x = np.array([[5 * R, 5 * R, R - g_w], [5 * R + 2 * R - g_pp, 5 * R, R - g_w]])
    n_h = hertz.hertz_constant(E, NU, R)
    raw = _two_sphere_raw(n, g_pp, g_w, x)
    q, arr = yadelib.measure(x, R, A, c, raw, np.zeros((n, 3)), n_h)
    assert q["energy_pp"] == pytest.approx(float(hertz.energy(n_h, g_pp)), rel=1e-14)
    assert q["energy_pw"] == pytest.approx(float(hertz.energy(n_h, g_w)), rel=1e-14)
    # wall contact: sphere is id1, wall z- (id 4) is -5, normal towards the wall, branch to the plane
    assert list(arr["id1"]) == [0, 0] and list(arr["id2"]) == [1, -5]
    np.testing.assert_allclose(arr["normal"][1], [0, 0, -1])
    np.testing.assert_allclose(arr["branch"][1], [0, 0, -(R - g_w)], atol=1e-20)
    np.testing.assert_allclose(x[0] + arr["branch"][1], [5 * R, 5 * R, 0.0], atol=1e-20)
    np.testing.assert_allclose(arr["branch"][0], x[1] - x[0])
    assert arr["fn"][1] == pytest.approx(float(hertz.force(n_h, g_w)), rel=1e-14)
    assert arr["kn"][0] == pytest.approx(float(hertz.stiffness(n_h, g_pp)), rel=1e-14)
    assert list(arr["is_wall"]) == [False, True]
    # the force on the bottom wall (pushed in -z at z = 0) gives no sigma33 by itself; the wall
    # stress of the record is sum f x / V with the contact on the plane
    assert q["sigma"][2, 2] == pytest.approx(0.0, abs=1e-9)
    assert q["n_contacts"] == 1 and q["n_wall_contacts"] == 1


def test_measure_sigma33_is_top_wall_force_over_area():
    n = 1
    lx = 10 * R
    A, c = geometry.compaction_box((lx, lx, 10 * R), 0.0)
    g = 1e-3 * R
    x = np.array([[5 * R, 5 * R, 10 * R - R + g]])
    n_h = hertz.hertz_constant(E, NU, R)
    raw = {"id1": np.array([n + 5]), "id2": np.array([0]), "pen": np.array([g]),
           "kno": np.array([n_h]), "normal": np.array([[0.0, 0.0, -1.0]])}
    q, _ = yadelib.measure(x, R, A, c, raw, np.zeros((1, 3)), n_h)
    assert q["sigma"][2, 2] == pytest.approx(float(hertz.force(n_h, g)) / lx**2, rel=1e-12)


@dataclasses.dataclass
class _Sec:
    law: str = "hertz"
    friction: float = 0.0
    wall_law: str = "box"
    kind: str = "rigid"
    gravity: tuple = (0.0, 0.0, 0.0)
    container: str = "walls"
    shear_mode: str = "tilt"


class _FakeScene:
    def __init__(self, **kw):
        self.contact = _Sec(law=kw.get("law", "hertz"), friction=kw.get("friction", 0.0),
                            wall_law=kw.get("wall_law", "box"))
        self.walls = _Sec(kind=kw.get("kind", "rigid"), friction=kw.get("wall_friction", 0.0))
        self.body_forces = _Sec(gravity=kw.get("gravity", (0.0, 0.0, 0.0)))
        self.loading = _Sec(container=kw.get("container", "walls"))
        self.probes = _Sec(shear_mode=kw.get("shear_mode", "tilt"))


def test_check_supported_accepts_the_weightless_frictionless_scene(tiny_scene):
    yadelib.check_supported(tiny_scene)
    assert yadelib.effects(tiny_scene) == ["hertz_normal_contact", "rigid_frictionless_walls"]


@pytest.mark.parametrize("kw, key", [
    ({"friction": 0.3}, "contact.friction"),
    ({"wall_friction": 0.1}, "walls.friction"),
    ({"gravity": (0.0, 0.0, -9.81)}, "body_forces.gravity"),
    ({"law": "linear"}, "contact.law"),
    ({"wall_law": "facet"}, "contact.wall_law"),
    ({"kind": "elastic"}, "walls.kind"),
    ({"container": "cylinder"}, "loading.container"),
    ({"container": "periodic", "shear_mode": "slide"}, "probes.shear_mode"),
])
def test_check_supported_names_the_unsupported_effect(kw, key):
    with pytest.raises(yadelib.UnsupportedEffect, match=key.replace(".", r"\.")):
        yadelib.check_supported(_FakeScene(**kw))


def test_check_supported_accepts_a_periodic_cell():
    sc = _FakeScene(container="periodic")
    yadelib.check_supported(sc)
    assert yadelib.effects(sc) == ["hertz_normal_contact", "periodic_cell"]


def test_measure_periodic_takes_the_image_across_a_face():
    """Two spheres touching through the x face: the branch is the pair vector to the image
    (YADE's cellDist), the stress the contact virial, no wall."""
    L, g = 10 * R, 1e-3 * R
    A = np.diag([L, L, L])
    c = np.full(3, 0.5 * L)
    x = np.array([[0.5 * R, 0.5 * L, 0.5 * L], [L - 1.5 * R + g, 0.5 * L, 0.5 * L]])
    n_h = hertz.hertz_constant(7e9, 0.3, R)
    raw = {"id1": np.array([0]), "id2": np.array([1]), "pen": np.array([g]),
           "kno": np.array([n_h]), "normal": np.array([[-1.0, 0.0, 0.0]]),
           "cell_dist": np.array([[-1.0, 0.0, 0.0]])}
    q, arrays = yadelib.measure_periodic(x, R, A, c, raw, np.zeros((2, 3)), n_h)
    np.testing.assert_allclose(arrays["branch"], [[-(2 * R - g), 0.0, 0.0]], rtol=1e-12)
    f = float(hertz.force(n_h, g))
    assert q["sigma"][0, 0] == pytest.approx(f * (2 * R - g) / L**3, rel=1e-12)
    assert q["sigma"][1, 1] == 0 and q["energy_pw"] == 0 and q["n_wall_contacts"] == 0
    assert q["energy"] == pytest.approx(float(hertz.energy(n_h, g)), rel=1e-12)
    assert not arrays["is_wall"].any()
    np.testing.assert_array_equal(arrays["cell"], A)


def test_a_cell_too_narrow_for_yade_is_named():
    yadelib.check_cell_size(np.diag([7 * R, 10 * R, 10 * R]), R)
    with pytest.raises(ValueError, match=r"6\.00 radii wide.*particles\.count"):
        yadelib.check_cell_size(np.diag([10 * R, 10 * R, 6 * R]), R)


def _box():
    return geometry.compaction_box((10 * R, 10 * R, 10 * R), 0.0)


def test_check_configuration_passes_a_sane_state():
    A, c = _box()
    x = np.full((3, 3), 5 * R)
    yadelib.check_configuration(x, np.zeros((3, 3)), R, A, c, 0.01, 1e-9, 1.0, 1.0, 1e-12, "here")


@pytest.mark.parametrize("change, cause", [
    ({"nan": True}, "NaN"),
    ({"outside": True}, "left the box"),
    ({"overlap": 1.5}, "overlap"),
    ({"kinetic": 5.0}, "kinetic energy blow-up"),
])
def test_check_configuration_names_the_cause(change, cause):
    A, c = _box()
    x = np.full((3, 3), 5 * R)
    if change.get("nan"):
        x[1, 0] = np.nan
    if change.get("outside"):
        x[2, 2] = -0.1 * R
    with pytest.raises(yadelib.Divergence, match=f"step 7.*{cause}"):
        yadelib.check_configuration(x, np.zeros((3, 3)), R, A, c, change.get("overlap", 0.01),
                                    change.get("kinetic", 0.0), 1.0, 1.0, 1e-12, "step 7 (eps33 = 0.07)")


def test_box_tag_round_trips():
    A, c = geometry.compaction_box((1e-3, 2e-3, 3e-3), 0.123)
    A2, c2 = yadelib.box_from_tag(yadelib.box_tag(A, c))
    assert np.array_equal(A, A2) and np.array_equal(c, c2)
