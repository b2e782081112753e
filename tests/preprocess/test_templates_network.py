"""Fibre templates (Section 3.1) and the mass-spring network (Section 3.5)."""

import numpy as np
import pytest

from warpmuscle.errors import ParameterError
from warpmuscle.preprocess import FibreTemplate, build_network, fanned_template, make_template, parallel_template
from warpmuscle.preprocess.network import SPRING_FIBRE, SPRING_SLICE
from warpmuscle.preprocess.templates import even_points, hull_layers


def test_parallel_template_is_an_even_grid():
    """100 fibres: a 10 x 10 grid of cell centres, identical on every slice, 5 depth layers."""
    t = parallel_template(100)
    p = t.slice(0.0)
    np.testing.assert_allclose(np.unique(np.round(p[:, 0], 12)), (np.arange(10) + 0.5) / 10)
    np.testing.assert_allclose(t.slice(0.7), p)
    d = t.depth()
    assert sorted(np.bincount(d).tolist()) == [4, 12, 20, 28, 36]
    np.testing.assert_allclose(t.centre_at(0.3), [0.5, 0.5])


@pytest.mark.parametrize("n", [1, 2, 7, 37, 64, 101])
def test_any_fibre_count_is_honoured(n):
    """n_fibres is exactly what is asked for, all inside the square."""
    p = even_points(n)
    assert p.shape == (n, 2)
    assert (p > 0).all() and (p < 1).all()
    assert len(np.unique(np.round(p, 12), axis=0)) == n


def test_fanned_template_converges_at_the_insertion():
    """Fanned fibres span the origin plane and occupy a band of 30% width at the insertion."""
    t = fanned_template(64, insertion_width=0.3)
    x0, x1 = t.slice(0.0)[:, 0], t.slice(1.0)[:, 0]
    np.testing.assert_allclose(np.ptp(x1), 0.3 * np.ptp(x0), rtol=1e-12)
    assert (np.abs(t.slice(0.5)[:, 0] - 0.5) <= np.abs(x0 - 0.5) + 1e-12).all()


def test_templates_validate_polylines():
    """A fibre that runs backwards in z, or leaves the cube, is refused; unknown names suggest."""
    back = np.array([[0.5, 0.5, 1.0], [0.5, 0.5, 0.0]])
    with pytest.raises(ParameterError, match="increasing z"):
        FibreTemplate("bad", [back], np.array([[0.5, 0.5]]), back[::-1])
    out = np.array([[0.5, 0.5, 0.0], [1.5, 0.5, 1.0]])
    with pytest.raises(ParameterError, match="unit square"):
        FibreTemplate("bad", [out], np.array([[0.5, 0.5]]), out)
    with pytest.raises(ParameterError, match="did you mean 'parallel'"):
        make_template("paralel", 10)


def test_hull_layers_count_collinear_boundary_points():
    """Points on a hull edge belong to the outer layer."""
    g = np.stack(np.meshgrid(np.arange(3), np.arange(3)), -1).reshape(-1, 2).astype(float)
    d = hull_layers(g)
    assert d[4] == 1 and (np.delete(d, 4) == 0).all()


@pytest.mark.parametrize("make", [parallel_template, fanned_template])
def test_the_outer_ring_is_hull_layer_0_on_a_grid_and_a_perimeter_share_otherwise(make):
    """The fibres tied to the surface: on full grids (9, 25, 100, 400) exactly hull layer 0; at every
    count the share falls with the count like a perimeter's (hull peeling's layer 0 jumped: 30% of 50
    fibres, 36% of 100, 18% of 200), and the ring holds every fibre as near the boundary as its
    outermost one."""
    for n in (9, 25, 100, 400):
        t = make(n)
        np.testing.assert_array_equal(t.outer(), t.depth() == 0)
    shares = [make(n).outer().mean() for n in (25, 50, 100, 200, 400)]
    assert all(a > b for a, b in zip(shares, shares[1:])), shares
    assert (make(200).depth() == 0).mean() < 0.2 < make(200).outer().mean()
    L = make(200).layout
    d = np.minimum(np.minimum(L[:, 0], 1 - L[:, 0]), np.minimum(L[:, 1], 1 - L[:, 1]))
    assert make(200).outer()[np.isclose(d, d.min())].all()


def test_network_springs_and_stiffness_interpolation():
    """Fibre and slice springs by the template, stiffness from c_min (outer) to c_max (centre),
    and k mesh springs per outermost node."""
    t = parallel_template(25)  # 5 x 5: depths 0, 1, 2
    S = 4
    nodes = np.zeros((S, 25, 3))
    nodes[:, :, :2] = t.slice(0)[None] * 0.02
    nodes[:, :, 2] = np.linspace(0, 0.1, S)[:, None]
    mesh_v = np.random.default_rng(3).uniform(-0.01, 0.03, size=(300, 3))
    e = t.slice_edges()
    net = build_network(nodes, e, t.depth(), mesh_v, c_min=1.0, c_max=2.0, k_mesh=0.75,
                        mesh_connections=3, c_d=3e-5, c_s=0.05)
    assert (net.spring_kind == SPRING_FIBRE).sum() == 25 * (S - 1)
    assert (net.spring_kind == SPRING_SLICE).sum() == len(e) * S
    assert net.spring_stiffness.min() == pytest.approx(1.0)
    assert net.spring_stiffness.max() == pytest.approx(2.0)
    # a spring between two outermost nodes is c_min; one touching the centre is c_max
    d = t.depth()
    sl = net.springs[net.spring_kind == SPRING_SLICE][: len(e)]
    k = net.spring_stiffness[net.spring_kind == SPRING_SLICE][: len(e)]
    np.testing.assert_allclose(k[(d[sl[:, 0]] == 0) & (d[sl[:, 1]] == 0)], 1.0)
    np.testing.assert_allclose(k[(d[sl[:, 0]] == 2) | (d[sl[:, 1]] == 2)], 2.0)
    n_outer = (d == 0).sum() * S
    assert len(net.mesh_springs) == 3 * n_outer
    assert set(np.unique(net.mesh_springs[:, 0] % 25)) == set(np.flatnonzero(d == 0))
    np.testing.assert_allclose(net.spring_rest, np.linalg.norm(
        net.nodes[net.springs[:, 1]] - net.nodes[net.springs[:, 0]], axis=1))
    with pytest.raises(ParameterError, match="mesh_connections"):
        build_network(nodes, e, d, mesh_v, c_min=1, c_max=2, k_mesh=1, mesh_connections=0, c_d=0, c_s=0)
