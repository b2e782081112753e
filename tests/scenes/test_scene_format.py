"""Scene TOML: loading a bring-your-own scene, kinematic facts, and clear validation messages."""

import textwrap

import numpy as np
import pytest
import trimesh

from warpmuscle.geometry import capsule
from warpmuscle.scene import SceneError, attachment_ids, load_scene


@pytest.fixture()
def byo(tmp_path):
    """A bring-your-own scene: two 'bones' (capsules, in mm) joined by a hinge, one muscle mesh."""
    v, f = capsule(length=200.0, radius=15.0, n_around=16, n_along=20)
    trimesh.Trimesh(v + [0, 0, 120.0], f).export(tmp_path / "upper.stl")
    trimesh.Trimesh(v - [0, 0, 120.0], f).export(tmp_path / "lower.stl")
    mv, mf = capsule(length=180.0, radius=8.0, n_around=24, n_along=40)
    trimesh.Trimesh(mv + [30.0, 0, 0], mf).export(tmp_path / "muscle.stl")
    text = textwrap.dedent("""
        [scene]
        name = "byo"
        description = "two capsules and a muscle"
        units = "mm"

        [bodies.upper]
        mesh = "upper.stl"

        [bodies.lower]
        mesh = "lower.stl"
        parent = "upper"

        [joints.hinge]
        body = "lower"
        anchor = [0, 0, 0]
        axis = [0, 1, 0]
        range_deg = [0, 90]

        [sweeps.flexion]
        joint = "hinge"
        range_deg = [0, 90]
        step_deg = 10

        [muscles.m]
        mesh = "muscle.stl"
        origin = { body = "upper", end = "max", distance = 10, axis = [0, 0, 1] }
        insertion = { body = "lower", end = "min", distance = 10, axis = [0, 0, 1] }
        n_slices = 8
        n_fibres = 16
    """)
    path = tmp_path / "byo.toml"
    path.write_text(text)
    return path, text


def test_bring_your_own_scene_loads(byo):
    """A user's TOML with relative mesh paths loads; sweeps, crossing and reachable bones are right."""
    path, _ = byo
    s = load_scene(path)
    assert list(s.bodies) == ["upper", "lower"] and list(s.muscles) == ["m"]
    np.testing.assert_allclose(np.rad2deg(s.sweeps["flexion"].angles), np.arange(0, 91, 10))
    assert s.crosses("m", "flexion")
    assert s.muscle("m").params.n_slices == 8
    o, i = attachment_ids(s, "m")
    mv = s.muscle_mesh("m").vertices
    assert mv[o, 2].min() > mv[:, 2].max() - 0.0101 and mv[i, 2].max() < mv[:, 2].min() + 0.0101
    # the bone mesh is in metres in its body frame (rest frame = world here)
    assert np.ptp(s.bone_mesh("upper").vertices[:, 2]) == pytest.approx(0.23, rel=1e-6)
    # the hinge turns the lower bone about y: its tip moves from -z towards -x... at 90 deg
    tip = np.array([[0.0, 0.0, -0.235]])
    world = s.skeleton.poses({"hinge": np.array([0.0, np.pi / 2])})["lower"].apply(tip)
    np.testing.assert_allclose(world[1, 0], [-0.235, 0, 0], atol=1e-12)
    assert set(s.reachable_bones("m")) == {"upper", "lower"}


@pytest.mark.parametrize("edit, message", [
    (("n_slices = 8", "n_slice = 8"), "unknown key 'n_slice' (did you mean 'n_slices'?)"),
    (('mesh = "muscle.stl"', 'mesh = "nope.stl"'), "nope.stl not found"),
    (('insertion = { body = "lower"', 'insertion = { body = "shin"'), "body 'shin' does not exist"),
    (("axis = [0, 1, 0]", "axis = [0, 0, 0]"), "joints.hinge.axis: has zero length"),
    (('range_deg = [0, 90]\n        step', 'range_deg = [0, 120]\n        step'), "leaves joint 'hinge' range"),
    (('joint = "hinge"', 'joint = "hing"'), "did you mean 'hinge'"),
    (('units = "mm"', 'units = "m"'), "units look wrong"),
    (('parent = "upper"', 'parent = "uper"'), "did you mean 'upper'"),
    (("[sweeps.flexion]", "[sweep.flexion]"), "unknown key 'sweep' (did you mean 'sweeps'?)"),
])
def test_bad_scene_files_give_clear_messages(byo, tmp_path, edit, message):
    """Each mistake is reported with the file, the table and what is wrong."""
    path, text = byo
    old, new = edit
    text = textwrap.dedent(text)
    assert old.replace("\n        ", "\n") in text or old in text
    bad = text.replace(old.replace("\n        ", "\n"), new.replace("\n        ", "\n"))
    p = tmp_path / "bad.toml"
    p.write_text(bad)
    with pytest.raises(Exception) as e:
        s = load_scene(p)
        s.bone_mesh("upper")  # the units check happens when the mesh is read
    assert message in str(e.value)
    assert "bad.toml" in str(e.value) or "upper" in str(e.value)


def test_unknown_scene_name_suggests():
    """A misspelt bundled scene name suggests the nearest."""
    with pytest.raises(SceneError, match="did you mean 'lower_limb'"):
        load_scene("lower_limbs")


def test_overrides_apply_before_validation(byo):
    """Dotted overrides change a parameter; a bad one is refused like a bad file."""
    path, _ = byo
    s = load_scene(path, {"muscles.m.n_slices": 12})
    assert s.muscle("m").params.n_slices == 12
    with pytest.raises(SceneError, match="unknown key 'n_slicez'"):
        load_scene(path, {"muscles.m.n_slicez": 12})


def test_scene_module_does_not_import_scene_definitions():
    """Data flows one way: importing warpmuscle.scene loads no module of the scenes folder, and a
    builder module imports the scene module (never the reverse); loading a scene imports only the
    builder it names."""
    import subprocess
    import sys

    code = ("import sys, warpmuscle.scene as s; "
            "assert not any(m.startswith('warpmuscle.scenes') for m in sys.modules), sorted(sys.modules); "
            "print(s.list_builders())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "myosuite_leg" in out.stdout


def test_a_step_that_does_not_divide_the_range_ends_at_the_range(byo):
    """range_deg [0, 45] in steps of 20: frames 0, 20, 40 and 45 deg, never past the range's end."""
    path, text = byo
    path.write_text(text.replace("range_deg = [0, 90]\n        step_deg = 10", "range_deg = [0, 45]\n        step_deg = 20")
                    .replace("range_deg = [0, 90]\nstep_deg = 10", "range_deg = [0, 45]\nstep_deg = 20"))
    s = load_scene(path)
    np.testing.assert_allclose(np.rad2deg(s.sweeps["flexion"].angles), [0, 20, 40, 45], atol=1e-12)


def test_a_parent_cycle_names_the_scene_file(byo):
    """Two bodies that are each other's parent: the error names the file and the chain."""
    path, text = byo
    path.write_text(text.replace('[bodies.upper]\nmesh = "upper.stl"', '[bodies.upper]\nmesh = "upper.stl"\nparent = "lower"'))
    with pytest.raises(SceneError, match=r"byo\.toml.*cycle"):
        load_scene(path)


def test_bone_intake_is_cached_by_file_content(tmp_path):
    """A bone's cleaned (and repaired) mesh is built once and read back from the mesh cache equal in
    vertices, faces, intake report and repair report; a changed file or a damaged cache file is
    rebuilt, never trusted."""
    import trimesh

    from warpmuscle.preprocess import clean_mesh
    from warpmuscle.scene import cached_bone_intake

    src = tmp_path / "bone.obj"
    trimesh.creation.icosphere(subdivisions=2, radius=10.0).export(src)
    calls = []

    def build():
        calls.append(1)
        m = trimesh.load(src, force="mesh")
        return clean_mesh(m.vertices, m.faces, units="mm", name="bone"), {"action": "none", "changed": False}

    folder = tmp_path / "cache"
    a, ra = cached_bone_intake(folder, ["k", 1], src, build)
    b, rb = cached_bone_intake(folder, ["k", 1], src, build)
    assert len(calls) == 1
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    assert a.report == b.report and ra == rb and b.name == "bone"
    cached_bone_intake(folder, ["k", 2], src, build)  # other settings: another entry
    assert len(calls) == 2
    trimesh.creation.icosphere(subdivisions=1, radius=10.0).export(src)  # the file changed
    c, _ = cached_bone_intake(folder, ["k", 1], src, build)
    assert len(calls) == 3 and len(c.vertices) != len(a.vertices)
    for f in folder.glob("bone-*.npz"):
        f.write_bytes(b"not an npz")
    cached_bone_intake(folder, ["k", 1], src, build)
    assert len(calls) == 4


def test_cleared_muscles_attachments_and_rest_fibre_nodes_are_cached_exactly(byo, tmp_path):
    """What a scene computes from its bones at load (a loaded muscle cleared of them, the
    ``bone_distance`` attachment areas, the automatic via points that read both) and each sweep's
    rest fibre nodes pushed out of them come back from the mesh cache equal to computing them, with
    the same facts; a damaged cache file is rebuilt, and another clearance is another entry."""
    import json

    from warpmuscle.preprocess import preprocess
    from warpmuscle.scene import attachment_details
    from warpmuscle.setup import fibre_nodes_outside_bones, resolve_bones, resolve_muscle

    path, text = byo
    # the muscle overlaps both capsules by 3 mm (a segmentation overlap) and attaches by bone distance
    v, f = capsule(length=180.0, radius=8.0, n_around=24, n_along=40)
    trimesh.Trimesh(v + [20.0, 0, 0], f).export(path.parent / "muscle.stl")
    text = (text.replace('origin = { body = "upper", end = "max", distance = 10, axis = [0, 0, 1] }',
                         'origin = { body = "upper", bone_distance = 3 }\nclear_bones = 1\nvia_points = "auto"')
            .replace('insertion = { body = "lower", end = "min", distance = 10, axis = [0, 0, 1] }',
                     'insertion = { body = "lower", bone_distance = 3 }'))
    path.write_text(text)
    folder = tmp_path / "meshes"
    plain = load_scene(path)
    assert plain.cleared["m"]["vertices_moved"] > 0
    cold, warm = load_scene(path, mesh_cache=folder), load_scene(path, mesh_cache=folder)
    assert {p.name.split("-")[0] for p in folder.glob("*.npz")} >= {"cleared", "attachments"}
    for sc in (cold, warm):
        np.testing.assert_array_equal(sc.muscle_mesh("m").vertices, plain.muscle_mesh("m").vertices)
        assert sc.cleared["m"] == plain.cleared["m"]
        for a, b in zip(attachment_ids(sc, "m"), attachment_ids(plain, "m")):
            np.testing.assert_array_equal(a, b)
        assert json.loads(json.dumps(attachment_details(sc, "m"))) == json.loads(json.dumps(attachment_details(plain, "m")))
        assert [(b, p.tolist()) for b, p in sc.muscles["m"].via_points] == \
            [(b, p.tolist()) for b, p in plain.muscles["m"].via_points]
    for p in folder.glob("*.npz"):
        p.write_bytes(b"not an npz")
    again = load_scene(path, mesh_cache=folder)
    np.testing.assert_array_equal(again.muscle_mesh("m").vertices, plain.muscle_mesh("m").vertices)
    n = len(list(folder.glob("cleared-*.npz")))
    load_scene(path.parent / "byo.toml", {"muscles.m.clear_bones": 2}, mesh_cache=folder).muscle_mesh("m")
    assert len(list(folder.glob("cleared-*.npz"))) == n + 1

    su = resolve_muscle(plain, "m")
    fib = preprocess(su.mesh, {"ids": su.origin_ids}, {"ids": su.insertion_ids}, su.params)
    nodes = fib.network.nodes.copy()
    nodes[3] = [0.0, 0.0, 0.12]  # a node deep inside the upper capsule
    bones = resolve_bones(plain)
    want = fibre_nodes_outside_bones(nodes, su, bones, 1e-3)
    assert np.linalg.norm(want[3] - nodes[3]) > 5e-3
    for _ in range(2):
        got = fibre_nodes_outside_bones(nodes, su, bones, 1e-3, cache_dir=tmp_path / "bones")
        np.testing.assert_array_equal(got, want)
    assert len(list((tmp_path / "bones").glob("fibre-nodes-*.npz"))) == 1
