"""The fibre network's stiffness does not change with its discretisation (issue 11 item 2).

``SimParams.network_scaling = "continuum"`` keeps the bundle's axial stiffness, its pretension force,
the slices' and the mesh springs' totals and the surface's springs of the reference counts whatever
the fibre and slice counts; ``"particle"`` (every spring c m omega0^2 with the actual particle mass)
does not, which is what made `bench accuracy` find no fibre or slice count converged.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import warpmuscle as wm
import warpmuscle.kernels  # noqa: F401  (quiet Warp)
from warpmuscle.errors import ParameterError
from warpmuscle.examples import EXAMPLE_ATTACHMENTS as A
from warpmuscle.preprocess import PreprocessParams, select_vertices
from warpmuscle.sim import ModelBuilder, SimParams, WorldSpec

REF = (36, 12)


@pytest.fixture(scope="module")
def mesh():
    return wm.example_muscle(16, 24)


def _fibres(mesh, F, S):
    # one stiffness for every depth, so the reference's coefficients are exactly comparable
    p = PreprocessParams(n_fibres=F, n_slices=S, c_min=1.0, c_max=1.0)
    return wm.preprocess(mesh, A["origin"], A["insertion"], p)


def _model(mesh, fib, scaling, ref=REF):
    b = ModelBuilder()
    top, bottom = b.add_bone("top", None, None), b.add_bone("bottom", None, None)
    ident = (np.eye(3), np.zeros(3))
    att = [(select_vertices(mesh, A["origin"]), top, ident), (select_vertices(mesh, A["insertion"]), bottom, ident)]
    b.add_world(WorldSpec("m", mesh.vertices, mesh.faces, attachments=att, fibres=fib,
                          params=SimParams(network_scaling=scaling), reference_counts=ref))
    return b.finalize("cpu")


def _totals(model, fib):
    """Bundle axial stiffness (fibres in parallel, each fibre's springs in series) [N/m], the
    pretension force of all fibres per metre of fibre [N/m], and the slice, mesh and surface
    springs' summed stiffness per slice / in all / per edge [N/m]."""
    k = model.spring_stiffness.numpy().astype(float)
    kind = model.spring_kind
    rest = model.spring_rest.numpy().astype(float)
    ij = model.spring_indices.numpy()
    q0 = model.particle_q0.numpy().astype(float)
    length = np.linalg.norm(q0[ij[:, 1]] - q0[ij[:, 0]], axis=1)
    F, S = fib.n_fibres, fib.n_slices
    kf = k[kind == 2].reshape(S - 1, F)
    bundle = float(np.sum(1.0 / np.sum(1.0 / kf, axis=0)))
    # the fibres' summed pretension force, averaged over the slice gaps, per metre of mean fibre length
    tension = (k[kind == 2] * (length[kind == 2] - rest[kind == 2])).reshape(S - 1, F).sum(axis=1).mean()
    fibre_length = length[kind == 2].reshape(S - 1, F).sum(axis=0).mean()
    return {"bundle": bundle, "tension_per_length": float(tension / fibre_length),
            "slice_per_slice": float(k[kind == 3].sum() / S), "mesh": float(k[kind == 4].sum()),
            "surface_edge": float(np.mean(k[kind == 0]))}


def test_at_the_reference_counts_both_scalings_are_the_same_model(mesh):
    fib = _fibres(mesh, *REF)
    a, b = _model(mesh, fib, "continuum"), _model(mesh, fib, "particle")
    for name in ("spring_stiffness", "spring_damping", "anchor_stiffness", "spring_rest"):
        np.testing.assert_array_equal(getattr(a, name).numpy(), getattr(b, name).numpy(), err_msg=name)


@pytest.mark.parametrize("counts", [(16, 6), (100, 24)])
def test_continuum_network_keeps_the_reference_stiffness_at_other_counts(mesh, counts):
    ref = _totals(_model(mesh, _fibres(mesh, *REF), "continuum"), _fibres(mesh, *REF))
    fib = _fibres(mesh, *counts)
    cont = _totals(_model(mesh, fib, "continuum"), fib)
    part = _totals(_model(mesh, fib, "particle"), fib)
    # the bundle and its pretension: exact (series and parallel sums; float32 storage)
    assert cont["bundle"] == pytest.approx(ref["bundle"], rel=1e-6)
    assert cont["tension_per_length"] == pytest.approx(ref["tension_per_length"], rel=1e-5)
    assert cont["mesh"] == pytest.approx(ref["mesh"], rel=1e-6)
    assert cont["surface_edge"] == pytest.approx(ref["surface_edge"], rel=1e-6)
    # slices: a two-dimensional network per slice whose total grows with its edge count (about
    # 2.6 per fibre); per unit of muscle length it is the reference's S0 / S share
    assert cont["slice_per_slice"] * fib.n_slices / REF[1] == pytest.approx(
        ref["slice_per_slice"] * len(_edges(fib)) / len(_edges(_fibres(mesh, *REF))), rel=1e-6)
    # the particle scaling, by contrast, changes the bundle by the discretisation (what the
    # convergence study measured): by more than 30% at both counts
    assert max(part["bundle"] / ref["bundle"], ref["bundle"] / part["bundle"]) > 1.3


def _edges(fib):
    from warpmuscle.preprocess.templates import make_template

    return make_template(fib.params.template, fib.n_fibres).slice_edges()


def test_an_unknown_scaling_is_refused_by_name(mesh):
    with pytest.raises(ParameterError, match="network_scaling"):
        _model(mesh, _fibres(mesh, 16, 6), "per_spring")


def test_an_override_of_the_counts_discretises_the_same_muscle():
    """``--set scene.muscles.<m>.n_fibres=...`` (or n_slices) re-discretises the muscle of the scene
    as written: the network's coefficients keep holding at the written counts, so the model built
    from the overridden scene is the one built from the written scene with the same finer or coarser
    fibres (before, the override also moved the reference, which made a convergence check by
    override compare two different muscles: sartorius at the knee 100 vs 200 fibres 1.04 cm instead
    of 0.59)."""
    from warpmuscle.scene import load_scene
    from warpmuscle.setup import build_scene_model, resolve_bones, resolve_muscle

    written = load_scene("lower_limb")
    over = load_scene("lower_limb", {"muscles.gem_r.n_fibres": 9, "muscles.gem_r.n_slices": 6})
    s0, s1 = resolve_muscle(written, "gem_r"), resolve_muscle(over, "gem_r")
    assert (s1.params.n_fibres, s1.params.n_slices) == (9, 6)
    assert s1.network_reference == (s0.params.n_fibres, s0.params.n_slices) != (9, 6)
    fib = wm.preprocess(s1.mesh, {"ids": s1.origin_ids}, {"ids": s1.insertion_ids}, s1.params)
    models = [build_scene_model(resolve_bones(sc), [(su, fib, SimParams(), "gem_r")])[0]
              for sc, su in ((written, s0), (over, s1))]
    k0, k1 = (m.spring_stiffness.numpy() for m in models)
    np.testing.assert_array_equal(k0, k1)
    # and the reference is what makes the difference: at its own counts the network is stiffer
    own = dataclasses.replace(s1, network_reference=(9, 6))
    k_own = build_scene_model(resolve_bones(over), [(own, fib, SimParams(), "gem_r")])[0].spring_stiffness.numpy()
    assert not np.allclose(k_own, k1)


def test_scene_defaults_reach_every_muscle_and_keep_the_written_reference():
    """``--set scene.defaults.n_fibres=50`` (docs/sweeps.md) sets every muscle of the default scene,
    also those its builder makes and the scene file has no table for (before, only the muscles with
    a table got it: psoas_r kept 100 silently); the reference counts stay the scene's as written."""
    from warpmuscle.scene import load_scene
    from warpmuscle.setup import resolve_muscle

    written = load_scene("lower_limb")
    over = load_scene("lower_limb", {"defaults.n_fibres": 50})
    for m in written.muscles:
        s0, s1 = resolve_muscle(written, m), resolve_muscle(over, m)
        assert s1.params.n_fibres == 50, m
        assert s1.params.n_slices == s0.params.n_slices, m
        finer = ("sart_r", "bfsh_r", "psoas_r", "iliacus_r")  # 40 slices of the 20-slice muscle: network_reference
        own = (100, 20) if m in finer else (s0.params.n_fibres, s0.params.n_slices)
        assert s1.network_reference == s0.network_reference == own, m
    # a muscle's own table wins over [defaults]: the slice counts written for six muscles stay
    over = load_scene("lower_limb", {"defaults.n_slices": 10})
    own = {"sart_r": 40, "bfsh_r": 40, "psoas_r": 40, "iliacus_r": 40, "quad_fem_r": 20, "gem_r": 6}
    for m in written.muscles:
        assert resolve_muscle(over, m).params.n_slices == own.get(m, 10), m


def test_a_muscle_table_names_the_counts_its_network_holds_at():
    """``network_reference = [n_fibres, n_slices]`` in a muscle's table: the muscle is simulated at
    its own counts with the coefficients of the network at the reference counts (lower_limb's
    sartorius: 40 slices of the thesis's 20-slice muscle), so the model equals the one an override
    of the written 100-fibre muscle gives; bad values are refused by name."""
    from warpmuscle.scene import SceneError, load_scene
    from warpmuscle.setup import build_scene_model, resolve_bones, resolve_muscle

    sart = resolve_muscle(load_scene("lower_limb"), "sart_r")
    assert (sart.params.n_fibres, sart.params.n_slices, sart.network_reference) == (100, 40, (100, 20))
    named = load_scene("lower_limb", {"muscles.gem_r.n_fibres": 9, "muscles.gem_r.network_reference": [16, 6]})
    s1 = resolve_muscle(named, "gem_r")
    assert (s1.params.n_fibres, s1.network_reference) == (9, (16, 6))
    # the model from a scene written with 16 fibres and overridden to 9 is the same model
    via_override = load_scene("lower_limb", {"muscles.gem_r.n_fibres": 9})
    s2 = dataclasses.replace(resolve_muscle(via_override, "gem_r"), network_reference=(16, 6))
    fib = wm.preprocess(s1.mesh, {"ids": s1.origin_ids}, {"ids": s1.insertion_ids}, s1.params)
    k1, k2 = (build_scene_model(resolve_bones(sc), [(su, fib, SimParams(), "gem_r")])[0].spring_stiffness.numpy()
              for sc, su in ((named, s1), (via_override, s2)))
    np.testing.assert_array_equal(k1, k2)
    plain = dataclasses.replace(s1, network_reference=None)  # its own counts: another network
    k0 = build_scene_model(resolve_bones(named), [(plain, fib, SimParams(), "gem_r")])[0].spring_stiffness.numpy()
    assert not np.allclose(k0, k1)
    for bad in ([9], [0, 6], [9, 1], [9.5, 6], "9x6", [True, 6]):
        with pytest.raises(SceneError, match=r"muscles\.gem_r\.network_reference: must be \[n_fibres, n_slices\]"):
            load_scene("lower_limb", {"muscles.gem_r.network_reference": bad})


def _surface_model(mesh, fib, ref_vertices):
    b = ModelBuilder()
    top, bottom = b.add_bone("top", None, None), b.add_bone("bottom", None, None)
    ident = (np.eye(3), np.zeros(3))
    att = [(select_vertices(mesh, A["origin"]), top, ident), (select_vertices(mesh, A["insertion"]), bottom, ident)]
    b.add_world(WorldSpec("m", mesh.vertices, mesh.faces, attachments=att, fibres=fib, params=SimParams(),
                          reference_counts=REF, reference_vertices=ref_vertices))
    return b.finalize("cpu")


def test_a_finer_surface_of_the_same_muscle_keeps_every_springs_stiffness(mesh):
    """``reference_vertices`` (a scene muscle's ``surface_reference``, which ``bench accuracy``'s mesh
    factor sets): the spring unit m omega0^2 holds at the reference surface's particle mass, so a
    finer surface of the same muscle keeps its edge springs' N/m (a spring membrane's modulus does
    not depend on its edge length) and the network its bundle. Without it every spring of the finer
    model, the network's too, softened by the particle counts' ratio: the mesh factor of the
    convergence study measured a stiffness change (about 2x at 4x the faces), not a discretisation."""
    coarse = _surface_model(mesh, _fibres(mesh, *REF), None)
    # at its own count the reference is the same model, bit for bit
    same = _surface_model(mesh, _fibres(mesh, *REF), len(mesh.vertices))
    for name in ("spring_stiffness", "spring_damping", "anchor_stiffness", "particle_mass"):
        np.testing.assert_array_equal(getattr(coarse, name).numpy(), getattr(same, name).numpy(), err_msg=name)
    fine_mesh = wm.example_muscle(32, 48)
    assert len(fine_mesh.vertices) > 3 * len(mesh.vertices)
    fib = _fibres(fine_mesh, *REF)
    fine = _surface_model(fine_mesh, fib, len(mesh.vertices))
    held = _totals(fine, fib)
    plain = _totals(_surface_model(fine_mesh, fib, None), fib)
    ref = _totals(coarse, _fibres(mesh, *REF))
    # the unit is the reference particle mass: the muscle's mass (density x the volume its surface
    # encloses, 2% more for the finer polygon) over the reference particle count
    mass = float(fine.particle_mass.numpy().astype(float).sum() / coarse.particle_mass.numpy().astype(float).sum())
    assert 1.0 < mass < 1.05
    assert held["surface_edge"] == pytest.approx(ref["surface_edge"] * mass, rel=1e-5)
    assert held["bundle"] == pytest.approx(ref["bundle"] * mass, rel=1e-5)
    # each anchor keeps its N/m as well (the finer outline has about twice the anchors: holding each
    # outline's total instead, x sqrt(V0 / V), moved the finest rows further from the default in
    # bench accuracy, lower_limb rectus femoris at the knee 0.96 -> 1.19 cm, lhdl_hip iliacus 0.13 -> 0.15)
    ka, ka0 = fine.anchor_stiffness.numpy().astype(float), coarse.anchor_stiffness.numpy().astype(float)
    np.testing.assert_allclose(ka, ka0[0] * mass, rtol=1e-5)
    # the particle counts' ratio (surface + nodes) is what the plain model lost
    n0, n1 = len(mesh.vertices) + REF[0] * REF[1], len(fine_mesh.vertices) + REF[0] * REF[1]
    assert plain["surface_edge"] / ref["surface_edge"] == pytest.approx(mass * n0 / n1, rel=1e-5)
    assert plain["bundle"] / ref["bundle"] == pytest.approx(mass * n0 / n1, rel=1e-5)
    with pytest.raises(ParameterError, match="reference_vertices must be >= 4"):
        _surface_model(mesh, _fibres(mesh, *REF), 3)


def test_a_muscle_table_names_the_surface_its_springs_hold_at():
    """``surface_reference`` in a muscle's table reaches the setup and the model (the edge springs of
    the default mesh kept at a finer one); bad values are refused by name."""
    from warpmuscle.scene import SceneError, load_scene
    from warpmuscle.setup import build_scene_model, resolve_bones, resolve_muscle

    base = resolve_muscle(load_scene("lower_limb"), "gem_r")
    assert base.surface_reference is None
    over = {"builder.n_around": 32, "builder.n_along": 64}
    finer = load_scene("lower_limb", {**over, "muscles.gem_r.surface_reference": len(base.mesh.vertices)})
    s1 = resolve_muscle(finer, "gem_r")
    assert s1.surface_reference == len(base.mesh.vertices) < len(s1.mesh.vertices)

    def edge_k(scene, su):
        fib = wm.preprocess(su.mesh, {"ids": su.origin_ids}, {"ids": su.insertion_ids}, su.params)
        m = build_scene_model(resolve_bones(scene), [(su, fib, SimParams(collide_fibres=False), "gem_r")])[0]
        return float(np.mean(m.spring_stiffness.numpy()[m.spring_kind == 0]))

    plain = load_scene("lower_limb", over)
    k0, k1, k2 = edge_k(load_scene("lower_limb"), base), edge_k(finer, s1), edge_k(plain, resolve_muscle(plain, "gem_r"))
    assert k1 == pytest.approx(k0, rel=0.05) and k2 < 0.8 * k0  # (the finer polygon's volume: its mass)
    for bad in (3, 10.5, "many", True):
        with pytest.raises(SceneError, match=r"muscles\.gem_r\.surface_reference: must be a vertex count"):
            load_scene("lower_limb", {"muscles.gem_r.surface_reference": bad})
