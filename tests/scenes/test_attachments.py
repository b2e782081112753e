"""Attachment areas in scenes: the end rule, the report and its warnings, landmarks, and the scene
format's attachment forms (several bodies, ``bone = "PATH:D"``, ``ids = "@file"``)."""

import textwrap

import numpy as np
import pytest
import trimesh

from tests.conftest import shared_file
from warpmuscle.geometry import capsule
from warpmuscle.scene import (SceneError, attachment_details, attachment_ids, attachment_report,
                              attachment_report_lines, load_scene)


def _box(lo, hi):
    b = trimesh.creation.box(bounds=[lo, hi])
    return b


@pytest.fixture()
def bench(tmp_path):
    """A straight muscle (capsule along z, 180 mm + caps, radius 8 mm) from an upper bone block
    to a lower bone block, with a third block ('bump', fixed to the lower bone) touching the
    muscle's side 38..48 mm above its lower end: a neighbouring feature the muscle only passes."""
    mv, mf = capsule(length=180.0, radius=8.0, n_around=24, n_along=60)
    trimesh.Trimesh(mv, mf).export(tmp_path / "muscle.stl")
    _box([-20, -20, 97], [20, 20, 140]).export(tmp_path / "upper.stl")     # muscle top at z = 98
    _box([-20, -20, -140], [20, 20, -97]).export(tmp_path / "lower.stl")   # muscle bottom at z = -98
    _box([8.5, -20, -60], [30, 20, -50]).export(tmp_path / "bump.stl")     # touches x = 8 at z -60..-50
    _box([-20, -20, 141], [20, 20, 160]).export(tmp_path / "cap.stl")      # a second upper bone, fixed
    text = textwrap.dedent("""
        [scene]
        name = "bench"
        units = "mm"

        [bodies.upper]
        mesh = "upper.stl"

        [bodies.cap]
        mesh = "cap.stl"
        parent = "upper"

        [bodies.lower]
        mesh = "lower.stl"
        parent = "upper"

        [bodies.bump]
        mesh = "bump.stl"
        parent = "lower"

        [joints.hinge]
        body = "lower"
        anchor = [0, 0, -60]
        axis = [0, 1, 0]
        range_deg = [-90, 90]

        [sweeps.flexion]
        joint = "hinge"
        range_deg = [0, 60]
        step_deg = 30

        [muscles.m]
        mesh = "muscle.stl"
        origin = { body = "upper", bone_distance = 2 }
        insertion = { body = ["lower", "bump"], bone_distance = 2 }
    """)
    (tmp_path / "bench.toml").write_text(text)
    return tmp_path, text


def _write(tmp_path, text, old, new):
    assert old in text
    p = tmp_path / "edited.toml"
    p.write_text(text.replace(old, new))
    return p


def test_end_rule_drops_a_patch_mid_muscle(bench):
    """bone_distance on two bones (lower + bump) keeps the end cap at the lower bone and drops the
    patch where the muscle only touches the bump about 40 mm up; the report says so."""
    tmp, _ = bench
    s = load_scene(tmp / "bench.toml")
    o, i = attachment_ids(s, "m")
    v = s.muscle_mesh("m").vertices
    assert v[o, 2].min() > 0.095 and v[i, 2].max() < -0.095  # the two end caps only
    info = attachment_details(s, "m")[1]
    assert info["rule"] == "bone_distance" and info["bones"] == ["lower", "bump"]
    assert len(info["patches_dropped"]) == 1
    dropped = info["patches_dropped"][0]
    assert 35 < dropped["from_end_mm"] < 50 and dropped["centroid_m"][0] > 0.007
    rows = attachment_report(s)
    ins = next(r for r in rows if r["end"] == "insertion")
    assert ins["bones"] == ["lower", "bump"] and ins["from_end_fraction"] < 0.05
    assert any("dropped a patch" in w for w in ins["warnings"])
    # the cap below z = -95 mm (within 2 mm of the block at -97): a spherical zone 2 pi r h, h = 3 mm
    assert ins["area_m2"] == pytest.approx(2 * np.pi * 0.008 * 0.003, rel=0.25)
    assert any("insertion on lower+bump" in line for line in attachment_report_lines(rows))


def test_report_warns_about_an_area_not_at_an_end(bench):
    """An explicit point selection in the middle of the muscle is accepted but warned about."""
    tmp, text = bench
    p = _write(tmp, text, 'insertion = { body = ["lower", "bump"], bone_distance = 2 }',
               'insertion = { body = "lower", point = [8, 0, -10], radius = 6 }')
    rows = attachment_report(load_scene(p))
    ins = next(r for r in rows if r["end"] == "insertion")
    assert ins["from_end_fraction"] > 0.3
    assert any("not at an end of the muscle" in w for w in ins["warnings"])
    org = next(r for r in rows if r["end"] == "origin")
    assert not any("not at an end" in w for w in org["warnings"])


def test_end_rule_bridges_a_short_gap_and_reports_it(bench):
    """A muscle that stops 4 mm short of its bone (segmentation) still gets its end cap, and the
    gap is reported."""
    tmp, text = bench
    _box([-20, -20, -140], [20, 20, -102]).export(tmp / "lower_far.stl")
    p = _write(tmp, text, 'mesh = "lower.stl"', 'mesh = "lower_far.stl"')
    s = load_scene(p)
    _, i = attachment_ids(s, "m")
    assert s.muscle_mesh("m").vertices[i, 2].max() < -0.09
    info = attachment_details(s, "m")[1]
    assert info["gap_m"] == pytest.approx(0.004, abs=2e-4)
    ins = next(r for r in attachment_report(s) if r["end"] == "insertion")
    assert any("stops 4.0 mm short" in w for w in ins["warnings"])


def test_attachment_on_several_bodies_must_be_rigid(bench):
    """An area on bones that a joint moves apart is refused; fixed bones are accepted."""
    tmp, text = bench
    p = _write(tmp, text, 'origin = { body = "upper", bone_distance = 2 }',
               'origin = { body = ["upper", "cap"], bone_distance = 2 }')
    o, _ = attachment_ids(load_scene(p), "m")
    assert len(o) > 0
    p = _write(tmp, text, 'origin = { body = "upper", bone_distance = 2 }',
               'origin = { body = ["upper", "lower"], bone_distance = 2 }')
    with pytest.raises(SceneError, match="not fixed to each other"):
        load_scene(p)
    p = _write(tmp, text, 'origin = { body = "upper", bone_distance = 2 }',
               'origin = { body = ["upper", 3], bone_distance = 2 }')
    with pytest.raises(SceneError, match="must be a (body )?name or a list of (body )?names"):
        load_scene(p)


def test_bone_path_form_and_ids_file(bench):
    """``bone = "PATH:D"`` (the command line's form) and ``ids = "@file"`` work in scenes and
    give the same areas as the equivalent rules."""
    tmp, text = bench
    s0 = load_scene(tmp / "bench.toml")
    o0, _ = attachment_ids(s0, "m")
    p = _write(tmp, text, 'origin = { body = "upper", bone_distance = 2 }',
               'origin = { body = "upper", bone = "upper.stl:2" }')
    o1, _ = attachment_ids(load_scene(p), "m")
    np.testing.assert_array_equal(o0, o1)
    (tmp / "origin_ids.txt").write_text("\n".join(str(k) for k in o0) + "\n")
    p = _write(tmp, text, 'origin = { body = "upper", bone_distance = 2 }',
               'origin = { body = "upper", ids = "@origin_ids.txt" }')
    o2, _ = attachment_ids(load_scene(p), "m")
    np.testing.assert_array_equal(o0, o2)
    (tmp / "bad_ids.txt").write_text("1, 2, x3\n")
    p = _write(tmp, text, 'origin = { body = "upper", bone_distance = 2 }',
               'origin = { body = "upper", ids = "@bad_ids.txt" }')
    with pytest.raises(SceneError, match="'x3' is not a vertex id"):
        load_scene(p)
    p = _write(tmp, text, 'origin = { body = "upper", bone_distance = 2 }',
               'origin = { body = "upper", bone = "upper.stl" }')
    with pytest.raises(SceneError, match='must be "PATH:D"'):
        load_scene(p)


@pytest.mark.parametrize("new, message", [
    ('origin = { body = "upper", bone_distance = 2, end_fraction = 1.5 }', "must be a fraction in (0, 1]"),
    ('origin = { body = "upper", bone_distance = 2, end_fraction = "no" }', "must be a positive finite number, got 'no'"),
    ('origin = { body = "upper", end = "max", distance = 5, end_fraction = 0.2 }', "applies to the bone_distance rule"),
    ('origin = { body = "upper", bone_distance = -1 }', "must be a positive finite number, got -1"),
    ('origin = { body = "upper", bone_distance = 2, ids = [1, 2] }', "has 2 selection rules"),
    ('origin = { body = "upper", landmark = "lesser_trochanter" }', "needs a positive radius"),
])
def test_attachment_mistakes_are_clear(bench, new, message):
    """Bad attachment tables name the key and what is wrong."""
    tmp, text = bench
    p = _write(tmp, text, 'origin = { body = "upper", bone_distance = 2 }', new)
    with pytest.raises(SceneError) as e:
        load_scene(p)
    assert message in str(e.value) and ("muscles.m.origin" in str(e.value) or "[muscles.m].origin" in str(e.value))


def test_unknown_landmark_lists_the_known_ones(bench):
    """A landmark the scene does not know is one clear error (this scene marks no bone)."""
    tmp, text = bench
    p = _write(tmp, text, 'origin = { body = "upper", bone_distance = 2 }',
               'origin = { body = "upper", landmark = "lesser_trochanter", radius = 5 }')
    with pytest.raises(SceneError, match="no landmark 'lesser_trochanter'.*knows: none"):
        attachment_ids(load_scene(p), "m")


@pytest.mark.realdata
def test_lhdl_hip_attachments_at_the_lesser_trochanter():
    """In lhdl_hip psoas and iliacus insert within 2 cm of the lesser trochanter (found on the
    femur), far from the femoral head, and every area sits at an end of its muscle."""
    shared_file("lhdl", "LHDL_R_femur.stl")
    s = load_scene("lhdl_hip")
    marks = s.landmarks()
    assert {"femoral_head_centre", "greater_trochanter", "lesser_trochanter"} <= set(marks)
    lt, head = marks["lesser_trochanter"]["pos"], marks["femoral_head_centre"]["pos"]
    assert 0.04 < np.linalg.norm(lt - head) < 0.08
    rows = attachment_report(s)
    for r in rows:
        assert r["from_end_fraction"] < 0.25, r
        assert not any("not at an end" in w for w in r["warnings"]), r
    for m in ("psoas", "iliacus"):
        ins = next(r for r in rows if r["muscle"] == m and r["end"] == "insertion")
        c = np.asarray(ins["centroid_m"])
        assert ins["landmark"] == "lesser_trochanter" and ins["landmark_m"] < 0.02
        assert np.linalg.norm(c - head) > 0.04
    # the old rule's choice (3 mm from the femur) now drops the femoral head and neck patch
    s3 = load_scene("lhdl_hip", {"muscles.iliacus.insertion": {"body": "femur", "bone_distance": 3}})
    ins = next(r for r in attachment_report(s3, ["iliacus"]) if r["end"] == "insertion")
    assert ins["patches_dropped"] and np.linalg.norm(np.asarray(ins["centroid_m"]) - lt) < 0.03
    assert all(np.linalg.norm(np.asarray(p["centroid_m"]) - head) < 0.04 for p in ins["patches_dropped"])


@pytest.mark.realdata
def test_femur_landmarks_bodyparts3d():
    """On the BodyParts3D femur the lesser trochanter found on the shape lies within 6 mm of the
    README's location, (-95.9, -58.3, 746.0) mm; the greater trochanter is lateral of the head."""
    from warpmuscle.anatomy import femur_landmarks
    from warpmuscle.preprocess import load_mesh

    f = load_mesh(shared_file("bodyparts3d", "femur_r.obj"), units="mm", keep_largest=True, require_closed=False)
    lm = femur_landmarks(f)
    assert np.linalg.norm(lm["lesser_trochanter"] - np.array([-95.9, -58.3, 746.0]) * 1e-3) < 0.006
    assert lm["greater_trochanter"][0] < lm["femoral_head_centre"][0] - 0.04  # lateral (-x)
