"""What happens when things go wrong (docs/errors.md): nothing lost, nothing run from files, every bad
input one clear `warpmuscle: error:` line with exit status 2, never a traceback."""

from __future__ import annotations

import errno
import os

import h5py
import numpy as np
import pytest
import trimesh

from warpmuscle.cli import main
from warpmuscle.errors import MeshError, OutputError
from warpmuscle.geometry import capsule
from warpmuscle.paths import safe_filename

pytest.importorskip("mujoco")

SMALL = ["--muscles", "gem_r", "--thresholds", "5", "--set", "scene.muscles.gem_r.n_fibres=9",
         "--set", "scene.sweeps.hip_flexion.step_deg=25"]


def _one_error(capsys, *needles) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("warpmuscle: error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("cache"))


# ------------------------------------------------------------------------------------------ data loss

def test_writers_refuse_to_replace_files_of_another_kind(tmp_path, capsys, cache):
    """`run` and `preprocess` leave an STL, a text file and the other's output untouched."""
    stl = tmp_path / "good.stl"
    v, f = capsule(length=100.0, radius=10.0)
    trimesh.Trimesh(v, f).export(stl)
    text = tmp_path / "notes.txt"
    text.write_text("my notes\n")
    before = {p: p.read_bytes() for p in (stl, text)}
    for target in (stl, text):
        assert main(["run", *SMALL, "--cache-dir", cache, "-o", str(target), "-q"]) == 2
        _one_error(capsys, "is not a warpmuscle run file", "refusing to replace")
        assert main(["preprocess", "--example", "--n-fibres", "9", "--n-slices", "5", "-o", str(target), "-q"]) == 2
        _one_error(capsys, "is not a warpmuscle preprocessing file")
    assert {p: p.read_bytes() for p in before} == before
    run = tmp_path / "run.h5"
    assert main(["run", *SMALL, "--cache-dir", cache, "-o", str(run), "-q"]) == 0
    capsys.readouterr()
    stamp = run.read_bytes()
    assert main(["preprocess", "--example", "--n-fibres", "9", "--n-slices", "5", "-o", str(run), "-q"]) == 2
    _one_error(capsys, "is not a warpmuscle preprocessing file (warpmuscle-run)")
    # the same run again may replace its own file; another run needs --fresh
    assert main(["run", *SMALL, "--cache-dir", cache, "-o", str(run), "-q"]) == 0
    capsys.readouterr()
    other = [a if a != "5" else "7" for a in SMALL]
    assert main(["run", *other, "--cache-dir", cache, "-o", str(run), "-q"]) == 2
    _one_error(capsys, "holds the results of another run", "--fresh")
    with h5py.File(run) as h5:
        assert "adaptive_5deg" in h5["muscles/gem_r/hip_flexion/lines"]
    assert main(["run", *other, "--cache-dir", cache, "-o", str(run), "-q", "--fresh"]) == 0
    with h5py.File(run) as h5:
        assert "adaptive_7deg" in h5["muscles/gem_r/hip_flexion/lines"]
    assert stamp  # (the first file was complete)


def test_a_pickle_in_the_checkpoint_folder_is_never_loaded(tmp_path, capsys, cache):
    """A crafted pickle (and a crafted HDF5 checkpoint) in the partial folder is not executed or
    trusted: the run simulates, and the output is the same as a clean run's."""
    out = tmp_path / "pwn.h5"
    part = tmp_path / ".pwn.h5.partial"
    part.mkdir()
    marker = tmp_path / "executed"
    payload = (b"cos\nsystem\n(S'touch " + str(marker).encode() + b"'\ntR.")
    (part / "hip_flexion.pkl").write_bytes(payload)
    from warpmuscle.h5.partial import Checkpoint

    with h5py.File(Checkpoint(part, "x").path("hip_flexion"), "w") as h5:  # right name, wrong key and content
        h5.attrs["format"] = "warpmuscle-partial"
        h5.attrs["key"] = "forged"
    assert main(["run", *SMALL, "--cache-dir", cache, "-o", str(out), "-q"]) == 0
    assert not marker.exists() and not part.exists()
    ref = tmp_path / "ref.h5"
    assert main(["run", *SMALL, "--cache-dir", cache, "-o", str(ref), "-q"]) == 0
    with h5py.File(out) as a, h5py.File(ref) as b:
        np.testing.assert_array_equal(a["muscles/gem_r/hip_flexion/fibres/moment_arm"][()],
                                      b["muscles/gem_r/hip_flexion/fibres/moment_arm"][()])


def test_names_never_become_paths():
    """Names are encoded before they touch a path: no separator, no '..', no leading dot."""
    for name in ("../../escaped", "/etc/passwd", ".hidden", "a b", "é", "x" * 5000, ""):
        s = safe_filename(name)
        assert "/" not in s and ".." not in s and not s.startswith(".") and 0 < len(s) <= 80, s
    assert safe_filename("psoas_r") == "psoas_r"
    assert safe_filename("a/b") != safe_filename("a_b")


def test_a_sweep_named_like_a_path_stays_in_its_checkpoint_folder(tmp_path):
    """The checkpoint of a sweep named '../../escaped' is a hashed file inside the partial folder."""
    from warpmuscle.h5.partial import Checkpoint

    ck = Checkpoint(tmp_path / ".x.h5.partial", "k")
    p = ck.path("../../escaped")
    assert p.parent == tmp_path / ".x.h5.partial" and p.name.startswith("sweep-")


def test_disk_full_is_one_clear_error_and_loses_nothing(tmp_path, capsys, cache, monkeypatch):
    """The disk filling while the run file is written: one error naming the file and the free space,
    no temporary left, the simulated sweeps kept; the rerun finishes without simulating again."""
    from warpmuscle import study
    from warpmuscle.h5 import run as h5run

    out = tmp_path / "full.h5"
    real = h5run.write_run_group

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(h5run, "write_run_group", full)
    assert main(["run", *SMALL, "--cache-dir", cache, "-o", str(out), "-q"]) == 2
    line = _one_error(capsys, str(out), "the disk is full", "free", "kept in")
    assert "Errno" not in line
    assert not out.exists() and not list(tmp_path.glob(".full.h5.*.tmp"))
    assert len(list((tmp_path / ".full.h5.partial").iterdir())) == 2  # both sweeps (knee: no gem_r world)
    monkeypatch.setattr(h5run, "write_run_group", real)
    calls = []
    sim = study.simulate_sweep
    monkeypatch.setattr(study, "simulate_sweep", lambda *a, **k: calls.append(a[1]) or sim(*a, **k))
    assert main(["run", *SMALL, "--cache-dir", cache, "-o", str(out), "-q"]) == 0
    assert calls == [] and out.exists() and not (tmp_path / ".full.h5.partial").exists()


def test_a_failed_write_of_any_hdf5_file_removes_its_temporary(tmp_path):
    """atomic_h5: an error while writing leaves neither a temporary nor a changed file."""
    from warpmuscle.h5.common import atomic_h5

    target = tmp_path / "t.h5"
    target.write_bytes(b"old")
    with pytest.raises(OutputError, match="the disk is full"):
        with atomic_h5(target) as h5:
            h5["x"] = np.arange(10)
            raise OSError(errno.ENOSPC, "No space left on device")
    assert target.read_bytes() == b"old" and not list(tmp_path.glob(".t.h5.*"))


# ------------------------------------------------------------------------------------------ tracebacks

@pytest.mark.parametrize("args, needles", [
    (["run", "--seed", "999999999999999999999999"], ["study.seed", "[0, 2^63)"]),
    (["run", "--method", "nope"], ["--method 'nope'"]),
    (["report", "x.h5", "--method", "nope"], ["--method 'nope'"]),
    (["scene", "render", "lower_limb", "-o", "x.xyz"], ["'.xyz'", ".png"]),
    (["run", "-o", "d/" + "x" * 5000 + ".h5"], ["too long"]),
])
def test_bad_arguments_are_one_line(args, needles, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "d").mkdir()
    assert main(args) == 2
    _one_error(capsys, *needles)


def test_cuda_without_a_gpu_is_refused_before_work(capsys, tmp_path):
    import warp as wp

    wp.init()
    if wp.get_cuda_device_count() > 0:
        pytest.skip("this machine has a CUDA device")
    assert main(["run", "--device", "cuda", "-o", str(tmp_path / "x.h5")]) == 2
    _one_error(capsys, "no CUDA device")


def test_bad_config_files(tmp_path, capsys):
    """Non-UTF-8 bytes and a TOML nested 100k deep are one line each."""
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"[study]\nseed = 1\n\xff\xfe\n")
    assert main(["run", "--config", str(bad), "-o", str(tmp_path / "x.h5")]) == 2
    _one_error(capsys, "not UTF-8", "line 3")
    deep = tmp_path / "deep.toml"
    deep.write_text("a = " + "[" * 100_000 + "]" * 100_000 + "\n")
    assert main(["run", "--config", str(deep), "-o", str(tmp_path / "x.h5")]) == 2
    _one_error(capsys, "nested too deeply")


def test_outputs_in_read_only_folders_or_naming_files(tmp_path, capsys, cache):
    """report/bench/--cache-dir/--plot pointing at a file or a read-only folder: refused before work."""
    if os.geteuid() == 0:
        ro = None  # root writes anywhere: only the 'is a file' cases apply
    else:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
    afile = tmp_path / "afile"
    afile.write_text("x")
    run = tmp_path / "r.h5"
    assert main(["run", *SMALL, "--cache-dir", cache, "-o", str(run), "-q"]) == 0
    capsys.readouterr()
    assert main(["report", str(run), "-o", str(afile)]) == 2
    _one_error(capsys, "is a file, not a folder")
    assert main(["bench", "scaling", "-o", str(afile)]) == 2
    _one_error(capsys, "is a file, not a folder")
    assert main(["run", *SMALL, "--cache-dir", str(afile), "-o", str(tmp_path / "y.h5"), "-q"]) == 2
    _one_error(capsys, "--cache-dir", "is a file")
    assert main(["preprocess", "--example", "--n-fibres", "9", "--n-slices", "5", "-o", str(tmp_path / "p.h5"),
                 "--plot", str(afile / "x.png")]) == 2
    _one_error(capsys, "does not exist")
    assert not (tmp_path / "p.h5").exists()  # refused before the .h5 was written
    if ro is not None:
        assert main(["report", str(run), "-o", str(ro / "rep")]) == 2
        _one_error(capsys, "not writable")


def test_report_on_a_damaged_file_writes_nothing(tmp_path, capsys, cache):
    """Flipped bytes or a missing group: one error, and no report folder left behind."""
    run = tmp_path / "r.h5"
    assert main(["run", *SMALL, "--cache-dir", cache, "-o", str(run), "-q"]) == 0
    data = bytearray(run.read_bytes())
    flipped = tmp_path / "flipped.h5"
    data[100:4000] = bytes(b ^ 0xFF for b in data[100:4000])
    flipped.write_bytes(bytes(data))
    missing = tmp_path / "missing.h5"
    missing.write_bytes(run.read_bytes())
    with h5py.File(missing, "a") as h5:
        del h5["muscles/gem_r/hip_flexion/fibres"]
    capsys.readouterr()
    for bad in (flipped, missing):
        rep = tmp_path / f"rep_{bad.stem}"
        assert main(["report", str(bad), "-o", str(rep)]) == 2
        _one_error(capsys, str(bad))
        assert not rep.exists()


# ------------------------------------------------------------------------------------------ silent results

def test_unsettled_frames_are_named_and_set_the_exit_status(tmp_path, capsys, cache):
    """--set sweep.max_substeps=2 (no refinement at dt/2): every frame unsettled, named by `run` and
    `report`, exit 1."""
    out = tmp_path / "u.h5"
    assert main(["run", *SMALL, "--cache-dir", cache, "-o", str(out), "-q", "--set", "sweep.min_substeps=1",
                 "--set", "sweep.max_substeps=2", "--set", "sweep.refine_substeps=0"]) == 1
    text = capsys.readouterr().out
    assert "UNSETTLED gem_r/hip_flexion: 6 of 6 frames" in text
    assert main(["report", str(out), "-o", str(tmp_path / "rep")]) == 1
    assert "UNSETTLED gem_r/hip_flexion" in capsys.readouterr().out
    assert "not clean" in (tmp_path / "rep" / "metrics.md").read_text()
    # --allow-unsettled: still named, exit 0
    assert main(["report", str(out), "-o", str(tmp_path / "rep2"), "--allow-unsettled"]) == 0
    assert "UNSETTLED gem_r/hip_flexion" in capsys.readouterr().out


def test_studies_that_would_be_empty_are_refused(tmp_path, capsys, cache):
    """One frame (step_deg larger than the range) or no muscle crossing the sweeps: refused."""
    assert main(["run", "--muscles", "gem_r", "--set", "scene.sweeps.hip_flexion.step_deg=200",
                 "--cache-dir", cache, "-o", str(tmp_path / "a.h5")]) == 2
    _one_error(capsys, "hip_flexion", "at least 3")
    assert main(["run", "--muscles", "gem_r", "--sweeps", "knee_flexion", "--cache-dir", cache,
                 "-o", str(tmp_path / "b.h5")]) == 2
    _one_error(capsys, "nothing to simulate")


def _tube(tmp_path, name, transform=None, faces=None):
    v, f = capsule(length=100.0, radius=10.0, n_around=16, n_along=20)
    if transform is not None:
        v = transform(v)
    p = tmp_path / name
    trimesh.Trimesh(v, f if faces is None else faces(f), process=False).export(p)
    return p


@pytest.mark.parametrize("make, message", [
    (lambda t: _tube(t, "inv.stl", faces=lambda f: f[:, ::-1]), "inside out"),
    (lambda t: _tube(t, "half.stl", faces=lambda f: np.vstack([f[: len(f) // 2], f[len(f) // 2:, ::-1]])),
     "not consistently oriented"),
    (lambda t: _tube(t, "far.stl", transform=lambda v: v + 1e10), "units look wrong"),
    (lambda t: _tube(t, "huge.stl", transform=lambda v: np.vstack([v[:1] * 0 + 1e30, v[1:]])), "from the origin"),
])
def test_bad_meshes_are_refused_at_intake(tmp_path, make, message):
    from warpmuscle.preprocess import load_mesh

    with pytest.raises(MeshError, match=message):
        load_mesh(make(tmp_path), units="mm")


def test_a_truncated_or_random_stl_says_what_is_wrong(tmp_path, capsys):
    good = _tube(tmp_path, "good.stl")
    data = good.read_bytes()
    (tmp_path / "cut.stl").write_bytes(data[: len(data) // 2])
    (tmp_path / "rand.stl").write_bytes(np.random.default_rng(0).integers(0, 256, 3000, dtype=np.uint8).tobytes())
    for name, needle in (("cut.stl", "truncated"), ("rand.stl", "not a valid STL")):
        assert main(["preprocess", str(tmp_path / name), "--units", "mm", "--origin", "end:min:8",
                     "--insertion", "end:max:8", "-o", str(tmp_path / "o.h5")]) == 2
        line = _one_error(capsys, needle)
        assert "charset" not in line


def test_two_equal_components_are_not_halved(tmp_path):
    from warpmuscle.preprocess import clean_mesh

    v, f = capsule(length=100.0, radius=10.0, n_around=16, n_along=20)
    v2 = np.vstack([v, v + [50.0, 0, 0]])
    f2 = np.vstack([f, f + len(v)])
    with pytest.raises(MeshError, match="the same size"):
        clean_mesh(v2, f2, units="mm", keep_largest=True)


def test_attachments_next_to_each_other_are_refused():
    from warpmuscle.errors import AttachmentError
    from warpmuscle.examples import example_muscle
    from warpmuscle.preprocess import preprocess_ids

    m = example_muscle()
    k = int(np.argmax(m.vertices[:, 2]))
    near = np.argsort(np.linalg.norm(m.vertices - m.vertices[k], axis=1))[1]
    with pytest.raises(AttachmentError, match="apart"):
        preprocess_ids(m, [k], [near])


def test_a_dropped_mesh_component_is_said_in_the_run_output(tmp_path, capsys):
    """keep_largest dropping a piece of a muscle mesh is a note in `run`'s output, not silent."""
    import textwrap

    v, f = capsule(length=200.0, radius=15.0, n_around=12, n_along=12)
    trimesh.Trimesh(v + [0, 0, 120.0], f).export(tmp_path / "upper.stl")
    trimesh.Trimesh(v - [0, 0, 120.0], f).export(tmp_path / "lower.stl")
    mv, mf = capsule(length=180.0, radius=8.0, n_around=16, n_along=24)
    sv, sf = capsule(length=10.0, radius=2.0, n_around=6, n_along=4)
    trimesh.Trimesh(np.vstack([mv + [30.0, 0, 0], sv + [60.0, 0, 0]]), np.vstack([mf, sf + len(mv)]),
                    process=False).export(tmp_path / "muscle.stl")
    (tmp_path / "s.toml").write_text(textwrap.dedent("""
        [scene]
        name = "pieces"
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
        range_deg = [0, 60]
        step_deg = 20
        [muscles.m]
        mesh = "muscle.stl"
        keep_largest = true
        origin = { body = "upper", end = "max", distance = 10, axis = [0, 0, 1] }
        insertion = { body = "lower", end = "min", distance = 10, axis = [0, 0, 1] }
        n_slices = 6
        n_fibres = 9
    """))
    rc = main(["run", "--scene", str(tmp_path / "s.toml"), "--thresholds", "5", "--cache-dir", str(tmp_path / "c"),
               "-o", str(tmp_path / "r.h5"), "-q", "--set", "sweep.max_substeps=400"])
    out = capsys.readouterr().out
    assert rc in (0, 1) and "note: m: its mesh had 2 connected components" in out, out


# ------------------------------------------------------------------------------------------ hostile use (15th session)

@pytest.mark.parametrize("args, needles", [
    (["run", "--dt", "0"], ["--dt", "must be positive"]),  # was dropped silently (the default used)
    (["run", "--muscles", ""], ["--muscles is empty"]),  # was "every muscle"
    (["run", "--thresholds", ","], ["--thresholds is empty"]),
    (["bench", "throughput", "--quick", "--device", "tpu"], ["study.device = 'tpu'"]),
    (["bench", "accuracy", "--quick", "--factors", "nope"], ["unknown factor 'nope'", "direction"]),
    (["bench", "accuracy", "--quick", "--max-minutes", "-1"], ["--max-minutes", "must be positive"]),
    (["run", "--set", "scene.builder.n_around=2"], ["[builder] n_around", "whole number >= 6"]),
    (["run", "--set", "scene.builder.clearance=-1"], ["[builder] clearance"]),
    (["run", "--set", "scene.builder.through_via_points=1"], ["[builder] through_via_points", "true or false"]),
    (["run", "--set", 'scene.builder.sesamoid_bodies=["patela_r"]'],
     ["[builder] sesamoid_bodies", "unknown body 'patela_r'", "patella_r"]),
    (["run", "--thresholds", "1e9"], ["study.thresholds_deg", "(0, 180] deg"]),
    (["run", "--scene", "adir"], ["adir: is a folder, not a file"]),
    (["run", "--scene", "bp3d_knee", "--set", "scene.joints.knee_flexion.anchor=[0, 0, 1e12]"],
     ["joints.knee_flexion.anchor", "more than 100 m"]),  # (was accepted, then the run diverged)
    (["run", "--set", "scene.muscles.gem_r.mesh_connections=100000"], ["mesh_connections", "1..64"]),
    (["run", "--set", "scene.muscles.sart_r.generator.n_around=2"],  # (was a traceback in the tube's construction)
     ["muscles.sart_r.generator.n_around", "whole number >= 6", "got 2"]),
    (["run", "--set", "scene.muscles.bfsh_r.generator.n_along=2.5"],
     ["muscles.bfsh_r.generator.n_along", "whole number >= 8"]),
    (["report", "adir"], ["adir: is a folder, not a file"]),
])
def test_hostile_arguments_are_one_line(args, needles, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "adir").mkdir()
    assert main([*args, *(["-o", str(tmp_path / "out")] if args[0] == "bench" else
                          ["-o", "x.h5"] if args[0] == "run" else [])]) == 2
    _one_error(capsys, *needles)
    assert not (tmp_path / "x.h5").exists()


def test_a_text_mesh_in_latin1_loads_and_a_binary_or_broken_one_says_what_is_wrong(tmp_path):
    from warpmuscle import load_mesh

    v, f = capsule(length=100.0, radius=10.0, n_around=16, n_along=20)
    text = "".join(f"v {a} {b} {c}\n" for a, b, c in v) + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f)
    good = tmp_path / "accents.obj"
    good.write_bytes("# modèle exporté\n".encode("latin-1") + text.encode())
    m = load_mesh(good, units="mm")
    assert len(m.faces) == len(f)
    binary = tmp_path / "binary.obj"
    binary.write_bytes(bytes(range(256)) * 8)
    with pytest.raises(MeshError, match="binary.obj: not a text OBJ file"):
        load_mesh(binary, units="mm")
    broken = tmp_path / "broken.obj"
    broken.write_text(text + "f 1 2 99999\n")
    with pytest.raises(MeshError, match="broken.obj: not a valid OBJ file: a face refers to"):
        load_mesh(broken, units="mm")
    with pytest.raises(MeshError, match="is a folder, not a file"):
        load_mesh(tmp_path, units="mm")


def test_sweep_files_with_nothing_to_sweep_or_days_of_cells_are_refused(tmp_path, capsys):
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    assert main(["sweep", str(empty), "-o", str(tmp_path / "e.h5")]) == 2
    _one_error(capsys, "nothing to sweep")
    huge = tmp_path / "huge.toml"
    huge.write_text('[grid]\n"sim.stiffness_frequency" = [' + ", ".join(str(1000 + k) for k in range(201)) + "]\n"
                    '"sim.global_damping" = [' + ", ".join(str(100 + k) for k in range(60)) + "]\n")
    assert main(["sweep", str(huge), "-o", str(tmp_path / "h.h5")]) == 2
    _one_error(capsys, "12060 cells (201 x 60)", "max_cells = 10000")
    assert not (tmp_path / "e.h5").exists() and not (tmp_path / "h.h5").exists()


def test_report_draws_nan_fibres_and_refuses_arrays_of_the_wrong_length(tmp_path, capsys, cache):
    run = tmp_path / "r.h5"
    assert main(["run", *SMALL, "--cache-dir", cache, "-o", str(run), "-q"]) == 0
    nan = tmp_path / "nan.h5"
    nan.write_bytes(run.read_bytes())
    with h5py.File(nan, "a") as h5:
        d = h5["muscles/gem_r/hip_flexion/fibres/moment_arm_smoothed"]
        d[...] = np.nan
    capsys.readouterr()
    assert main(["report", str(nan), "-o", str(tmp_path / "rep_nan")]) == 0  # (was a matplotlib traceback)
    assert (tmp_path / "rep_nan" / "gem_r_hip_flexion.png").exists()
    short = tmp_path / "short.h5"
    short.write_bytes(run.read_bytes())
    with h5py.File(short, "a") as h5:
        a = h5["muscles/gem_r/hip_flexion/angle"][()]
        del h5["muscles/gem_r/hip_flexion/angle"]
        h5["muscles/gem_r/hip_flexion/angle"] = a[:3]
    assert main(["report", str(short), "-o", str(tmp_path / "rep_short")]) == 2
    _one_error(capsys, "damaged or incomplete run file", "its angle 3")
    assert main(["report", str(run), "-o", str(tmp_path / "rep_frame"), "--frame", "2"]) == 2  # (was ignored)
    _one_error(capsys, "--frame 2", "--store-geometry")
    newer = tmp_path / "newer.h5"
    newer.write_bytes(run.read_bytes())
    with h5py.File(newer, "a") as h5:
        h5.attrs["format_version"] = "99"
    assert main(["report", str(newer), "-o", str(tmp_path / "rep_newer")]) == 2
    _one_error(capsys, "newer warpmuscle", "format version 99")


def test_the_python_api_checks_its_arguments_as_the_command_line_does(tmp_path):
    import warpmuscle as wm
    from warpmuscle.errors import WarpMuscleError

    mesh = wm.example_muscle() if callable(getattr(wm, "example_muscle", None)) else None
    cases = [
        (lambda: wm.load_scene(None), "must be a path"),
        (lambda: wm.load_scene("lower_limb", overrides="x"), "overrides must be a dict"),
        (lambda: wm.run(workers=0), "workers must be an integer >= 1"),
        (lambda: wm.run(seed=-1), "study.seed = -1"),
        (lambda: wm.run(dt=1e-4), "unknown keyword 'dt'"),
        (lambda: wm.run(thresholds_deg="5"), "study.thresholds_deg"),
        (lambda: wm.run(config="x"), "config must be a StudyConfig"),
        (lambda: wm.run(device="tpu"), "study.device = 'tpu'"),
        (lambda: wm.sweep({}, tmp_path / "s.h5"), "nothing to sweep"),
        (lambda: wm.sweep({"grid": 5}, tmp_path / "s.h5"), "'grid' must be a table"),
        (lambda: wm.sweep(tmp_path / "x.toml", None), "output must be a path"),
        (lambda: wm.preprocess("muscle.obj", {}, {}), "load it first with warpmuscle.load_mesh"),
        (lambda: wm.PreprocessParams(n_fibres="a"), "n_fibres must be an integer"),
        (lambda: wm.save_preprocessed(None, tmp_path / "p.h5"), "expected the MuscleFibres"),
        (lambda: wm.load_preprocessed(tmp_path / "nope.h5"), "preprocessing file not found"),
    ]
    if mesh is not None and isinstance(mesh, wm.Mesh):
        n = len(mesh.vertices)
        cases += [(lambda: wm.preprocess_ids(mesh, [-1, 0], [n - 1]), "origin vertex id -1 is outside"),
                  (lambda: wm.preprocess(mesh, {}, {}, {"n_fibres": 8}), "params must be a PreprocessParams")]
    for call, needle in cases:
        with pytest.raises(WarpMuscleError, match=__import__("re").escape(needle)):
            call()


@pytest.mark.parametrize("text, needle", [
    ("end:max", "no distance"),
    ("end:max:abc", "the distance 'abc' is not a number"),
    ("ids:1,2,x", "the id 'x' is not a whole number"),
    ("point:1,2:3", "needs 3 coordinates, got 2"),
    ("ids:@adir", "adir: is a folder, not a file"),
    ("ids:@nope.txt", "nope.txt: file not found"),
])
def test_a_bad_selection_says_which_part_is_wrong_and_the_form(text, needle, tmp_path, monkeypatch):
    from warpmuscle.errors import AttachmentError
    from warpmuscle.preprocess.attachments import parse_selection

    monkeypatch.chdir(tmp_path)
    (tmp_path / "adir").mkdir()
    with pytest.raises(AttachmentError) as e:
        parse_selection(text)
    assert needle in str(e.value) and "the form is" in str(e.value), str(e.value)
