"""Scene loading: the shipped scenes load; every malformed scene gives SceneError naming the key."""
from __future__ import annotations

import copy
import tomllib

import pytest
from hypothesis import given, settings, strategies as st

from gma import scene as scene_mod
from gma.scene import SceneError, from_dict, load

from conftest import SCENES


def base() -> dict:
    return tomllib.loads((SCENES / "tiny.toml").read_text())


@pytest.mark.parametrize("name", ["tiny", "small", "paper"])
def test_shipped_scenes_load(name):
    sc = load(SCENES / f"{name}.toml")
    assert sc.name == name
    assert len(sc.probe_steps()) == len(sc.loading.probe_eps33)
    path = sc.compaction_steps()
    assert path[0] == 0.0 and path[-1] == pytest.approx(sc.loading.final_eps33)


def test_paper_scene_is_the_papers():
    sc = load(SCENES / "paper.toml")
    assert sc.particles.count == 7357
    assert sc.particles.radius == 250e-6
    assert sc.material.young == 7e9 and sc.material.poisson == 0.30
    assert sc.particles.rel_density == 0.58 and sc.loading.final_eps33 == 0.41
    assert sc.contact.friction == 0 and sc.body_forces.gravity == (0.0, 0.0, 0.0)
    # 2e-5 rather than the 1e-4 first planned: YADE probes at 1e-4 rearranged the
    # small packing (see scenes/paper.toml); tiny keeps 1e-4.
    assert sc.probes.set == "paper9" and sc.probes.magnitude == 2e-5
    assert sc.probes.scheme == "central"
    assert len(sc.loading.probe_eps33) == 41


def test_box_gives_exact_density(tiny_scene):
    lx, ly, lz = tiny_scene.box0
    assert tiny_scene.particle_volume / (lx * ly * lz) == pytest.approx(0.52, rel=1e-14)
    assert lz / lx == pytest.approx(tiny_scene.particles.aspect)


def test_hash_identifies_content():
    a, b = from_dict(base()), from_dict(base())
    assert a.hash == b.hash
    d = base()
    d["particles"]["seed"] = 2
    assert from_dict(d).hash != a.hash
    # defaults written out explicitly do not change the hash
    d = base()
    d["material"]["density"] = 2500.0
    assert from_dict(d).hash == a.hash


def _set(d, dotted, value):
    section, key = dotted.split(".")
    d.setdefault(section, {})[key] = value
    return d


def _del(d, dotted):
    section, key = dotted.split(".")
    del d[section][key]
    return d


MALFORMED = [
    # (mutation, key expected in the message)
    (lambda d: _del(d, "particles.count"), "particles.count"),
    (lambda d: _del(d, "material.young"), "material.young"),
    (lambda d: _del(d, "loading.probe_eps33"), "loading.probe_eps33"),
    (lambda d: _set(d, "particles.count", "150"), "particles.count"),
    (lambda d: _set(d, "particles.count", 150.5), "particles.count"),
    (lambda d: _set(d, "particles.count", 0), "particles.count"),
    (lambda d: _set(d, "particles.radius", 0.0), "particles.radius"),
    (lambda d: _set(d, "particles.radius", -1e-4), "particles.radius"),
    (lambda d: _set(d, "material.poisson", 0.5), "material.poisson"),
    (lambda d: _set(d, "material.poisson", -1.0), "material.poisson"),
    (lambda d: _set(d, "particles.rel_density", 0.0), "particles.rel_density"),
    (lambda d: _set(d, "particles.rel_density", 0.75), "particles.rel_density"),
    (lambda d: _set(d, "loading.final_eps33", 1.0), "loading.final_eps33"),
    (lambda d: _set(d, "loading.final_eps33", -0.1), "loading.final_eps33"),
    (lambda d: _set(d, "probes.magnitude", -1e-4), "probes.magnitude"),
    (lambda d: _set(d, "probes.set", "nine"), "probes.set"),
    (lambda d: _set(d, "probes.scheme", "forward"), "probes.scheme"),
    (lambda d: _set(d, "contact.friction", 0.3), "contact.friction"),
    (lambda d: _set(d, "body_forces.gravity", [0, 0, -9.81]), "body_forces.gravity"),
    (lambda d: _set(d, "walls.friction", 0.1), "walls.friction"),
    (lambda d: _set(d, "contact.law", "linear"), "contact.law"),
    (lambda d: _set(d, "contact.wall_law", "facet"), "contact.wall_law"),
    (lambda d: _set(d, "particles.radus", 1e-4), "particles.radus"),
    (lambda d: _set(d, "loading.probe_eps33", [0.2, 0.1]), "loading.probe_eps33"),
    (lambda d: _set(d, "loading.probe_eps33", [0.2, 0.5]), "loading.probe_eps33"),
    (lambda d: _set(d, "yade.damping", 1.5), "yade.damping"),
    (lambda d: _set(d, "yade.affine_premap", 1), "yade.affine_premap"),
    (lambda d: _set(d, "probes.shear_mode", "rotate"), "probes.shear_mode"),
    (lambda d: _set(d, "material.young", float("nan")), "material.young"),
    (lambda d: d.update({"partciles": {}}) or d, "partciles"),
    (lambda d: d.update({"loading": 3}) or d, "loading"),
]


@pytest.mark.parametrize("mutate,key", MALFORMED, ids=[k for _, k in MALFORMED])
def test_malformed_scene_names_the_key(mutate, key):
    d = mutate(copy.deepcopy(base()))
    with pytest.raises(SceneError) as exc:
        from_dict(d)
    assert key in str(exc.value)


def test_typo_suggests_closest_key():
    d = _set(base(), "particles.radus", 1e-4)
    with pytest.raises(SceneError, match="did you mean 'radius'"):
        from_dict(d)
    d = base()
    d["partciles"] = d.pop("particles")
    with pytest.raises(SceneError, match="did you mean 'particles'"):
        from_dict(d)


def test_message_names_value_and_allowed_range():
    with pytest.raises(SceneError) as exc:
        from_dict(_set(base(), "material.poisson", 0.7))
    msg = str(exc.value)
    assert "0.7" in msg and "(-1.0, 0.5)" in msg


def test_file_errors(tmp_path):
    with pytest.raises(SceneError, match="no such scene file"):
        load(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[particles\ncount = 3")
    with pytest.raises(SceneError, match="not valid TOML"):
        load(bad)
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(SceneError):
        load(binary)


@pytest.mark.parametrize("path", sorted(SCENES.glob("*.toml")), ids=lambda p: p.stem)
def test_to_toml_reloads_to_the_same_scene(path, tmp_path):
    sc = load(path)
    out = tmp_path / path.name
    out.write_text(scene_mod.to_toml(sc))
    back = load(out)
    assert back.hash == sc.hash
    assert back.to_dict() == sc.to_dict()


def test_to_toml_writes_every_key_and_escapes_strings(tiny_scene):
    sc = tiny_scene.with_changes(scene={"name": 'odd "name" \\ é'})
    data = tomllib.loads(scene_mod.to_toml(sc))
    assert data == sc.to_dict()


def test_with_changes_revalidates(tiny_scene):
    assert tiny_scene.with_changes(yade={"threads": 2}).yade.threads == 2
    with pytest.raises(SceneError, match="yade.threads"):
        tiny_scene.with_changes(yade={"threads": 0})


def test_reference_lists_every_key():
    text = scene_mod.reference_markdown()
    for section, fields in scene_mod.SCHEMA.items():
        for key in fields:
            assert f"`{section}.{key}`" in text


toml_values = st.recursive(
    st.none().map(lambda _: 0) | st.booleans() | st.integers(-10**6, 10**6)
    | st.floats(allow_nan=True) | st.text(max_size=8),
    lambda children: st.lists(children, max_size=4)
    | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=12,
)


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.text(max_size=10), toml_values, max_size=6))
def test_random_garbage_gives_a_scene_error_naming_where(doc):
    # scene.name and the particle counts are required, so no garbage document is a scene
    with pytest.raises(SceneError) as info:
        from_dict(doc)
    msg = str(info.value)
    unknown = [k for k in doc if k not in scene_mod.SCHEMA]
    if unknown:
        assert msg.startswith(f"[{unknown[0]}]: unknown section"), msg
    else:
        assert any(msg.startswith((f"[{s}]", f"{s}.")) for s in scene_mod.SCHEMA), msg


@settings(max_examples=300, deadline=None)
@given(section=st.sampled_from(sorted(scene_mod.SCHEMA)), value=toml_values, data=st.data())
def test_random_values_in_known_keys_give_only_scene_error(section, value, data):
    key = data.draw(st.sampled_from(sorted(scene_mod.SCHEMA[section])))
    d = copy.deepcopy(base())
    d.setdefault(section, {})[key] = value
    try:
        sc = from_dict(d)
    except SceneError as exc:
        # the message names the key that was set (a cross-key check names it as the bound)
        assert f"{section}.{key}" in str(exc), str(exc)
    else:
        # accepted: the value is the scene's, and the scene survives its own round trip
        got = sc.to_dict()[section][key]
        assert got == value or (isinstance(value, list) and got == [float(v) for v in value]), \
            (got, value)
        assert from_dict(sc.to_dict()).hash == sc.hash


def test_readme_scene_reference_is_the_generated_one():
    from conftest import REPO
    readme = (REPO / "README.md").read_text()
    assert scene_mod.reference_markdown() in readme, (
        "README's scene reference is stale: paste the output of `python -m gma scene-doc`")


def test_hash_covers_only_settings_that_differ_from_the_defaults():
    a = from_dict(base())
    d = base()
    d["pma"] = {"first_order_iterations": scene_mod.SCHEMA["pma"]["first_order_iterations"].default}
    assert from_dict(d).hash == a.hash
    assert "pma" not in from_dict(d).explicit_dict()
    d["pma"]["first_order_iterations"] = 7
    assert from_dict(d).hash != a.hash
    assert from_dict(d).explicit_dict()["pma"] == {"first_order_iterations": 7}


def test_hash_of_a_shipped_scene_is_pinned():
    """A record remembers its scene by this hash: a new setting (with a default that keeps the
    old behaviour) must not change it, or every record made before stops resuming."""
    from conftest import REPO
    assert scene_mod.load(REPO / "scenes" / "tiny.toml").hash == "62145201882b458a"


def test_a_renamed_key_is_read_under_its_new_name():
    """pma.periodic_ordering became pma.ordering (both containers): the scenes in records made
    before still load, to the same scene; both names at different values are refused."""
    d = base()
    d["pma"] = {"periodic_ordering": "amd"}
    old = from_dict(d)
    d["pma"] = {"ordering": "amd"}
    new = from_dict(d)
    assert old.pma.ordering == "amd" and old.hash == new.hash != from_dict(base()).hash
    d["pma"] = {"periodic_ordering": "amd", "ordering": "nested-dissection"}
    with pytest.raises(SceneError, match="periodic_ordering.*old name of ordering"):
        from_dict(d)
