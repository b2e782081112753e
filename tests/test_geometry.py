"""`run --store-geometry` stores every frame's fibres, surface and bone poses; `report` draws a frame."""

import h5py
import numpy as np
import pytest

from warpmuscle.cli import main

pytest.importorskip("mujoco")


def test_store_geometry_and_draw_a_frame(tmp_path, capsys):
    """The datasets are float32, compressed, in metres, with one entry per frame; the 3D figure of the
    chosen frame draws every fibre and the posed bones."""
    from warpmuscle.h5.run import open_run, read_geometry
    from warpmuscle.plots import plot_frame_3d

    out = tmp_path / "g.h5"
    assert main(["run", "--muscles", "gem_r", "--thresholds", "5", "--set", "scene.muscles.gem_r.n_fibres=9",
                 "--set", "scene.sweeps.hip_flexion.step_deg=25", "--cache-dir", str(tmp_path / "c"), "-o", str(out),
                 "-q", "--store-geometry"]) == 0
    with h5py.File(out) as h5:
        g = h5["muscles/gem_r/hip_flexion/geometry"]
        nodes, surf = g["fibre_nodes"], g["surface_vertices"]
        assert nodes.dtype == np.float32 and surf.dtype == np.float32
        assert nodes.compression == "gzip" and nodes.attrs["unit"] == "m" and surf.attrs["unit"] == "m"
        assert nodes.shape[0] == surf.shape[0] == 6 and nodes.shape[2] == 9
        assert list(nodes.attrs["dims"]) == ["frame", "slice", "fibre", "xyz"]
        assert {"femur_r", "pelvis"} <= set(g["bones"])
        np.testing.assert_allclose(np.linalg.det(g["bones/femur_r/rotation"][()]), 1.0, atol=1e-9)
        sim = h5["muscles/gem_r/hip_flexion/simulation"]
        # the stored surface is the simulated one: its centroid moves with the femur across the sweep
        assert np.linalg.norm(surf[-1].mean(axis=0) - surf[0].mean(axis=0)) > 1e-3
        assert "steps" in sim
    with open_run(out) as h5:
        geo = read_geometry(h5, "gem_r", "hip_flexion")
    fig = plot_frame_3d(geo, 3, "gem_r", "hip_flexion")
    views = [ax for ax in fig.axes if ax.name == "3d"]
    assert len(views) == 2 and all(len(ax.get_lines()) == 9 for ax in views)  # one polyline per fibre
    assert "frame 3 of 6" in fig._suptitle.get_text()
    capsys.readouterr()
    assert main(["report", str(out), "-o", str(tmp_path / "rep"), "--frame", "-1"]) == 0
    assert (tmp_path / "rep" / "gem_r_hip_flexion_frame5.png").is_file()
    assert main(["report", str(out), "-o", str(tmp_path / "rep2"), "--frame", "9"]) == 2
    assert "frames 0..5" in capsys.readouterr().err and not (tmp_path / "rep2").exists()
