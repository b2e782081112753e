"""The warpmuscle command line: version, preprocess, and clear errors."""

import subprocess
import sys

import h5py
import pytest

import warpmuscle
from warpmuscle.cli import main


def test_version(capsys):
    """--version prints the package version."""
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert warpmuscle.__version__ in capsys.readouterr().out


def test_preprocess_example_writes_a_file_and_a_summary(tmp_path, capsys):
    """`preprocess --example` writes an HDF5 file with the standard attributes and prints stages."""
    out = tmp_path / "ex.h5"
    png = tmp_path / "ex.png"
    assert main(["preprocess", "--example", "--n-fibres", "25", "--n-slices", "8", "--output", str(out),
                 "--plot", str(png)]) == 0
    text = capsys.readouterr().out
    assert "0 interior extrema" in text and "timings" in text and "25 (parallel template)" in text
    with h5py.File(out) as h5:
        assert h5.attrs["format"] == "warpmuscle-preprocess"
        for key in ("format_version", "package_versions", "git_revision", "created_utc", "command_line"):
            assert key in h5.attrs
        assert h5["fibres/fibre_nodes"].shape == (8, 25, 3)
        assert h5["fibres/fibre_nodes"].attrs["unit"] == "m"
        for name, ds in _datasets(h5):
            assert "unit" in ds.attrs and "dims" in ds.attrs, name
    assert png.stat().st_size > 10_000


def _datasets(h5):
    out = []
    h5.visititems(lambda n, o: out.append((n, o)) if isinstance(o, h5py.Dataset) else None)
    return out


def test_preprocess_mesh_file(tmp_path, capsys):
    """A mesh file in mm with end rules runs, and the cache folder is used on the second run."""
    import trimesh

    from warpmuscle.geometry import capsule

    v, f = capsule(length=100.0, radius=10.0, n_around=20, n_along=30)
    mesh = tmp_path / "m.stl"
    trimesh.Trimesh(v, f).export(mesh)
    args = ["preprocess", str(mesh), "--units", "mm", "--origin", "end:min:8", "--insertion", "end:max:8",
            "--n-fibres", "16", "--n-slices", "6", "--cache-dir", str(tmp_path / "c"), "-o", str(tmp_path / "o.h5")]
    assert main(args) == 0
    assert main(args) == 0
    assert "loaded from cache" in capsys.readouterr().out


@pytest.mark.parametrize("args, message", [
    (["preprocess", "nope.stl", "--units", "mm", "--origin", "end:min:1", "--insertion", "end:max:1"], "not found"),
    (["preprocess", "--example", "--set", "k_mes=1"], "did you mean 'k_mesh'"),
    (["preprocess", "--example", "--set", "n_slices=1"], "n_slices"),
    (["preprocess", "--example", "--origin", "sphere:1"], "unknown selection"),
    (["preprocess", "x.stl"], "missing --units, --origin, --insertion"),
    (["preprocess", "--example", "--output", "/nonexistent/dir/x.h5"], "does not exist"),
])
def test_errors_are_one_clear_line(args, message, capsys):
    """Bad input exits with status 2 and one message, never a traceback."""
    assert main(args) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_console_script_runs():
    """The installed `warpmuscle` entry point works as a module too."""
    out = subprocess.run([sys.executable, "-m", "warpmuscle.cli", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and "warpmuscle" in out.stdout


def test_scene_info_keeps_what_it_works_out_from_the_bones(tmp_path, monkeypatch, capsys):
    """`scene info` keeps the bones' intake and the muscles cleared of them in the default cache
    (as `run` does), so a second call prints the same from the cache; a named folder that cannot be
    a cache is one clear error (exit 2), and a working folder it cannot write just means no cache."""
    monkeypatch.chdir(tmp_path)
    assert main(["scene", "info", "bp3d_knee"]) == 0
    first = capsys.readouterr().out
    kinds = {p.name.split("-")[0] for p in (tmp_path / ".warpmuscle_cache" / "meshes").glob("*.npz")}
    assert {"bone", "cleared"} <= kinds
    assert main(["scene", "info", "bp3d_knee"]) == 0
    assert capsys.readouterr().out == first
    (tmp_path / "afile").write_text("not a folder")
    assert main(["scene", "info", "bp3d_knee", "--cache-dir", str(tmp_path / "afile")]) == 2
    assert "afile" in capsys.readouterr().err
    ro = tmp_path / "ro"  # (root writes there anyway: then this is only the cached case again)
    ro.mkdir()
    ro.chmod(0o555)
    monkeypatch.chdir(ro)
    try:
        assert main(["scene", "info", "bp3d_knee"]) == 0
        assert capsys.readouterr().out == first
    finally:
        ro.chmod(0o755)
