"""The scene resolves once into plain per-muscle setups; sim/ never sees a scene."""

import dataclasses

import numpy as np
import pytest

pytest.importorskip("mujoco")

import warpmuscle.scene as scene_mod  # noqa: E402
from warpmuscle.scene import load_scene  # noqa: E402
from warpmuscle.setup import resolve_bones, resolve_muscle  # noqa: E402


class _Stop(Exception):
    pass


def test_attachments_are_resolved_once_per_muscle_per_run(monkeypatch, tmp_path):
    """Preprocessing and every sweep of a muscle evaluate its attachment rule once in all (it was
    1 + number of sweeps), and the model is still built for every sweep."""
    import warpmuscle.simulate as S

    calls = []
    real = scene_mod.attachment_ids
    monkeypatch.setattr(scene_mod, "attachment_ids", lambda sc, m: calls.append(m) or real(sc, m))
    built = []

    def stop(model, *a, **k):
        built.append(model.world_count)
        raise _Stop

    monkeypatch.setattr(S, "run_sweep", stop)
    s = load_scene("lower_limb")
    fibres = S.preprocess_scene(s, ["gem_r"], cache_dir=str(tmp_path))
    sweeps = [sw for sw in s.sweeps if s.crosses("gem_r", sw)]
    assert sweeps
    for sw in sweeps + sweeps:
        with pytest.raises(_Stop):
            S.simulate_sweep(s, sw, fibres)
    assert calls == ["gem_r"]
    assert built == [1] * (2 * len(sweeps))


def test_scene_is_immutable_and_setups_are_plain_data():
    """A loaded Scene cannot be reassigned; a MuscleSetup holds arrays and names only, identical on
    a second request."""
    s = load_scene("lower_limb")
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.name = "other"
    m = resolve_muscle(s, "psoas_r")
    assert resolve_muscle(s, "psoas_r") is m
    assert isinstance(m.origin_ids, np.ndarray) and len(m.origin_ids) and len(m.insertion_ids)
    assert not np.intersect1d(m.origin_ids, m.insertion_ids).size
    assert set(m.reachable_bones) <= {b.name for b in resolve_bones(s) if b.vertices is not None}
    R, t = m.rest_poses[m.origin_body]
    np.testing.assert_allclose(np.asarray(R) @ np.asarray(R).T, np.eye(3), atol=1e-9)


def test_sim_package_does_not_import_the_scene():
    """No module of warpmuscle.sim imports warpmuscle.scene (data flows down)."""
    import ast
    import pathlib

    import warpmuscle.sim

    for path in pathlib.Path(warpmuscle.sim.__file__).parent.glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                mod = ("." * node.level) + (node.module or "")
                assert "scene" not in mod and "setup" not in mod, f"{path.name} imports {mod}"
            elif isinstance(node, ast.Import):
                assert not any("scene" in a.name for a in node.names), path.name


def test_fibre_nodes_wedged_between_two_bones_are_taken_out_of_both():
    """Nodes at rest inside two bones that nearly touch (bp3d_knee: the rectus femoris through the
    patella, which lies 0.2 mm from the femur): projecting bone by bone pushes them out of one into
    the other; the wedge step takes them out sideways, and nodes already clear are not moved."""
    import trimesh

    from warpmuscle.kernels.sdf import BoneSurface, signed_distance
    from warpmuscle.setup import BoneSetup, MuscleSetup, fibre_nodes_outside_bones

    box = trimesh.creation.box(extents=(0.02, 0.02, 0.02))
    a = BoneSetup("a", box.vertices - [0.0101, 0, 0], box.faces, True)  # faces at x = -0.1 and +0.1 mm
    b = BoneSetup("b", box.vertices + [0.0101, 0, 0], box.faces, True)
    ident = (np.eye(3), np.zeros(3))
    setup = MuscleSetup.__new__(MuscleSetup)
    object.__setattr__(setup, "reachable_bones", ("a", "b"))
    object.__setattr__(setup, "rest_poses", {"a": ident, "b": ident})
    rng = np.random.default_rng(0)
    wedged = np.c_[rng.uniform(-4e-4, 4e-4, 20), rng.uniform(-0.008, 0.008, (20, 2))]
    clear = np.array([[0.0, 0.0, 0.02], [0.0, 0.015, 0.0]])
    x = fibre_nodes_outside_bones(np.vstack([wedged, clear]), setup, [a, b], 1e-3)
    for bone in (a, b):
        d, _ = signed_distance(BoneSurface(bone.vertices, bone.faces), x, max_dist=0.05)
        assert d.min() > 0.999e-3, d.min()
    np.testing.assert_array_equal(x[-2:], clear)
