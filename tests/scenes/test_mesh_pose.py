"""Rest pose and held coordinates in the scene format: meshes captured away from the zero pose
(``mesh_pose_deg``) and sweeps that hold the other joints (``hold_deg``)."""

import textwrap

import numpy as np
import pytest
import trimesh

from warpmuscle.geometry import capsule
from warpmuscle.kinematics import axis_angle_matrix
from warpmuscle.scene import SceneError, load_scene

SCENE = """
[scene]
name = "{name}"
units = "mm"

[bodies.upper]
mesh = "upper.obj"

[bodies.lower]
mesh = "{lower}"
parent = "upper"

[bodies.foot]
mesh = "{foot}"
parent = "lower"

[joints.knee]
body = "lower"
anchor = [0, 0, 0]
axis = [0, 1, 0]
range_deg = [-90, 90]
{knee_pose}

[joints.ankle]
body = "foot"
anchor = [0, 0, -240]
axis = [1, 0, 0]
range_deg = [-60, 60]
{ankle_pose}

[sweeps.knee]
joint = "knee"
range_deg = [0, 60]
step_deg = 15
{hold}

[muscles.m]
mesh = "muscle.stl"
origin = {{ body = "upper", end = "max", distance = 10, axis = [0, 0, 1] }}
insertion = {{ body = "lower", end = "min", distance = 10, axis = [0, 0, 1] }}
"""


def _obj(path, v, f):
    """Write an OBJ with full double precision (STL would round to float32)."""
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in np.asarray(v, float).tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in np.asarray(f).tolist()]
    path.write_text("\n".join(lines) + "\n")


def _rotate(v, axis, deg, about):
    R = axis_angle_matrix(np.asarray(axis, float), np.deg2rad(deg))
    return (v - about) @ R.T + about


@pytest.fixture()
def scenes(tmp_path):
    """Scene A: meshes captured at the zero pose. Scene B: the same bones captured with the knee
    flexed 30 deg and the ankle at -20 deg (the lower leg's and foot's meshes turned accordingly),
    declared with mesh_pose_deg."""
    v, f = capsule(length=200.0, radius=15.0, n_around=16, n_along=20)
    _obj(tmp_path / "upper.obj", v + [0, 0, 120.0], f)
    lower = v - [0, 0, 120.0]
    foot = capsule(length=60.0, radius=10.0, n_around=12, n_along=8)[0] + [0, 40.0, -260.0]
    ff = capsule(length=60.0, radius=10.0, n_around=12, n_along=8)[1]
    _obj(tmp_path / "lower0.obj", lower, f)
    _obj(tmp_path / "foot0.obj", foot, ff)
    knee_c, ankle_c = np.zeros(3), np.array([0, 0, -240.0])
    lower_b = _rotate(lower, [0, 1, 0], 30, knee_c)
    # the foot is captured with the knee at 30 deg and the ankle at -20 deg: ankle first, then knee
    foot_b = _rotate(_rotate(foot, [1, 0, 0], -20, ankle_c), [0, 1, 0], 30, knee_c)
    _obj(tmp_path / "lower30.obj", lower_b, f)
    _obj(tmp_path / "foot30.obj", foot_b, ff)
    mv, mf = capsule(length=180.0, radius=8.0, n_around=24, n_along=40)
    trimesh.Trimesh(mv + [30.0, 0, 0], mf).export(tmp_path / "muscle.stl")
    a = tmp_path / "a.toml"
    a.write_text(SCENE.format(name="a", lower="lower0.obj", foot="foot0.obj", knee_pose="", ankle_pose="",
                              hold=""))
    b = tmp_path / "b.toml"
    # the ankle's anchor and axis are given in the rest (captured) frame: turned with the knee
    anc = _rotate(ankle_c[None], [0, 1, 0], 30, knee_c)[0]
    ax = axis_angle_matrix(np.array([0, 1.0, 0]), np.deg2rad(30)) @ [1.0, 0, 0]
    text = SCENE.format(name="b", lower="lower30.obj", foot="foot30.obj", knee_pose="mesh_pose_deg = 30",
                        ankle_pose="mesh_pose_deg = -20", hold="")
    text = text.replace("anchor = [0, 0, -240]", "anchor = [" + ", ".join(repr(float(x)) for x in anc) + "]")
    text = text.replace("axis = [1, 0, 0]", "axis = [" + ", ".join(repr(float(x)) for x in ax) + "]")
    b.write_text(text)
    return tmp_path, load_scene(a), load_scene(b)


def test_rotated_zero_pose_is_reproduced_exactly(scenes):
    """Bones captured at knee 30 deg and ankle -20 deg, declared as such, are at the same world
    positions as bones captured at the zero pose, at every coordinate value (to 1e-12 m); at the
    captured coordinates the skeleton leaves them where they were scanned."""
    _, a, b = scenes
    for knee in (-30.0, 0.0, 30.0, 75.0):
        for ankle in (-20.0, 0.0, 35.0):
            vals = {"knee": np.deg2rad([knee]), "ankle": np.deg2rad([ankle])}
            for body in ("lower", "foot"):
                wa = a.bone_mesh_world(body, a.coordinates_q(vals))
                wb = b.bone_mesh_world(body, b.coordinates_q(vals))
                np.testing.assert_allclose(wb, wa, atol=1e-12, err_msg=f"{body} knee {knee} ankle {ankle}")
    # the zero pose of b is a's rest; b's captured pose is its own rest
    np.testing.assert_allclose(b.bone_mesh_world("foot", b.coordinates_q({})), a.bone_mesh_world("foot"), atol=1e-12)
    captured = b.coordinates_q({"knee": np.deg2rad(30.0), "ankle": np.deg2rad(-20.0)})
    np.testing.assert_allclose(b.bone_mesh_world("foot", captured), b.bone_mesh_world("foot"), atol=1e-12)
    # sweeps go through the coordinates, holding the ankle at its zero: identical poses
    np.testing.assert_allclose(b.bone_mesh_world("foot", b.sweep_q("knee")), a.bone_mesh_world("foot", a.sweep_q("knee")),
                               atol=1e-12)


def test_sweep_holds_the_other_joints(scenes):
    """``hold_deg`` holds another joint at a fixed coordinate during a sweep (mesh pose included)."""
    tmp, a, _ = scenes
    text = (tmp / "b.toml").read_text().replace('step_deg = 15\n', 'step_deg = 15\nhold_deg = { ankle = 25 }\n')
    (tmp / "bh.toml").write_text(text)
    bh = load_scene(tmp / "bh.toml")
    assert bh.sweeps["knee"].hold == {"ankle": pytest.approx(np.deg2rad(25))}
    q = bh.sweep_q("knee")
    np.testing.assert_allclose(q["ankle"], np.deg2rad(25 + 20))  # held value less the captured -20
    ref = a.coordinates_q({"knee": a.sweeps["knee"].angles, "ankle": np.deg2rad(25.0)})
    np.testing.assert_allclose(bh.bone_mesh_world("foot", q), a.bone_mesh_world("foot", ref), atol=1e-12)


@pytest.mark.parametrize("old, new, message", [
    ("hold=", 'hold_deg = { knee = 5 }', "unknown key 'knee'"),
    ("hold=", 'hold_deg = { ankle = 80 }', "outside the joint's range"),
    ("knee_pose=", "mesh_pose_deg = 120", "outside the joint's range"),
])
def test_mesh_pose_and_hold_mistakes(scenes, old, new, message):
    """Holding the swept joint, or a value outside a joint's range, is a clear error."""
    tmp, _, _ = scenes
    kw = dict(name="c", lower="lower0.obj", foot="foot0.obj", knee_pose="", ankle_pose="", hold="")
    kw[old.rstrip("=")] = new
    (tmp / "c.toml").write_text(SCENE.format(**kw))
    with pytest.raises(SceneError, match=message):
        load_scene(tmp / "c.toml")
