"""The shared initial packing: no overlap, inside the box, exact density, reproducible."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import pdist

from gma.packing import PackingError, build_packing, load_packing, packing_for_scene

# The quench leaves at least half the requested gap (see gma.packing); the
# test demands strictly no overlap with the true radius.
R = 250e-6


def test_no_overlap_inside_box_exact_density(tiny_scene, tiny_packing):
    p = tiny_packing
    d = pdist(p.positions)
    assert d.min() - 2 * R >= 0.0
    assert p.min_gap == pytest.approx(d.min() - 2 * R)
    assert np.all(p.positions - R >= 0) and np.all(p.positions + R <= p.box)
    assert p.min_wall_gap >= 0
    solid = len(p.radii) * 4 / 3 * np.pi * R**3
    assert solid / np.prod(p.box) == pytest.approx(tiny_scene.particles.rel_density, rel=1e-13)
    assert p.rel_density == pytest.approx(tiny_scene.particles.rel_density, rel=1e-13)
    assert len(p.radii) == tiny_scene.particles.count


def test_same_seed_same_packing_different_seed_different(tiny_scene, tiny_packing):
    again = packing_for_scene(tiny_scene)
    np.testing.assert_array_equal(again.positions, tiny_packing.positions)
    other = packing_for_scene(tiny_scene.with_changes(particles={"seed": 2}))
    assert np.abs(other.positions - tiny_packing.positions).max() > R


def test_save_load_round_trip(tmp_path, tiny_packing):
    path = tmp_path / "sub" / "packing.npz"
    tiny_packing.save(path)
    back = load_packing(path)
    np.testing.assert_array_equal(back.positions, tiny_packing.positions)
    assert back.seed == tiny_packing.seed and back.min_gap == tiny_packing.min_gap
    assert not list(path.parent.glob("*.tmp*"))


def test_bad_packing_file_is_named(tmp_path):
    bad = tmp_path / "packing.npz"
    bad.write_text("not a zip")
    with pytest.raises(PackingError, match="packing.npz"):
        load_packing(bad)
    with pytest.raises(FileNotFoundError, match="make packing"):
        load_packing(tmp_path / "none.npz")


def test_too_dense_is_a_clear_error():
    side = (60 * 4 / 3 * np.pi * R**3 / 0.70) ** (1 / 3)
    with pytest.raises(PackingError, match="rel_density"):
        build_packing(60, R, [side] * 3, seed=1, max_rounds=5)


@pytest.mark.slow
def test_small_scene_packing_at_058():
    from gma.scene import load
    from conftest import SCENES
    p = packing_for_scene(load(SCENES / "small.toml"))
    assert p.min_gap >= 0 and p.min_wall_gap >= 0
    assert p.rel_density == pytest.approx(0.58, rel=1e-13)


def test_cli_keeps_a_matching_packing_and_rebuilds_another(tmp_path, tiny_scene):
    import os
    import time
    from gma.__main__ import main
    out = tmp_path / "packing.npz"
    assert main(["packing", "tiny", "--out", str(out)]) == 0
    first = out.read_bytes()
    os.utime(out, (time.time() - 100, time.time() - 100))
    old = out.stat().st_mtime
    assert main(["packing", "tiny", "--out", str(out)]) == 0
    assert out.read_bytes() == first and out.stat().st_mtime > old   # kept, touched for make
    assert main(["packing", "demo", "--out", str(out)]) == 0          # other particles: rebuilt
    assert load_packing(out).radii.size == 800


def test_bounded_quench_gives_an_overlap_free_packing():
    """The fallback quench (moves bounded by the neighbour-list skin, used where free L-BFGS
    steps carry spheres through one another: 15,000 spheres at 0.58, 112 s) on 400 spheres."""
    from gma.packing import _quench, gaps
    R = 250e-6
    side = (400 * 4 / 3 * np.pi * R ** 3 / 0.55) ** (1 / 3)
    box = np.full(3, side)
    p = _quench(400, R, box, 3, 1e-3, 60, None, bounded=True)
    pair_gap, wall_gap = gaps(p.positions, R, box)
    assert pair_gap >= 1e-3 * R * (1 - 1e-9) and wall_gap >= 0.5e-3 * R * (1 - 1e-9)
    assert np.all(pdist(p.positions) >= 2 * R)
    assert p.rel_density == pytest.approx(0.55, rel=1e-12)
