"""Property tests (hypothesis): generated scene TOML and meshes given to the command line give either a
result or one `warpmuscle: error:` line with exit status 2, never a traceback, never a changed input
file (docs/errors.md)."""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from warpmuscle.cli import main
from warpmuscle.geometry import capsule

SETTINGS = settings(max_examples=25, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def _digest(paths) -> dict:
    return {p: hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in paths}


def _check(capsys, rc, inputs_before, inputs):
    """The property: exit 0, or 2 with exactly one error line; no traceback; inputs unchanged."""
    out = capsys.readouterr()
    assert "Traceback" not in out.err and "Traceback" not in out.out, out.err
    assert rc in (0, 2), (rc, out.err[-2000:])
    if rc == 2:
        lines = out.err.strip().splitlines()
        errs = [ln for ln in lines if ln.startswith("warpmuscle: error:")]
        assert len(errs) == 1, out.err
    assert _digest(inputs) == inputs_before


# ------------------------------------------------------------------------------------------ scenes

_BASE = {
    "scene": {"name": "byo", "units": "mm"},
    "bodies": {"upper": {"mesh": "upper.stl"}, "lower": {"mesh": "lower.stl", "parent": "upper"}},
    "joints": {"hinge": {"body": "lower", "anchor": [0, 0, 0], "axis": [0, 1, 0], "range_deg": [0, 90]}},
    "sweeps": {"flexion": {"joint": "hinge", "range_deg": [0, 90], "step_deg": 10}},
    "muscles": {"m": {"mesh": "muscle.stl", "n_slices": 8, "n_fibres": 16,
                      "origin": {"body": "upper", "end": "max", "distance": 10, "axis": [0, 0, 1]},
                      "insertion": {"body": "lower", "end": "min", "distance": 10, "axis": [0, 0, 1]}}},
}


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f'"{k}" = {_toml_value(x)}' for k, x in v.items()) + " }"
    raise TypeError(v)


def _toml(data: dict) -> str:
    out = []
    for table, body in data.items():
        for name, entry in body.items():
            if isinstance(entry, dict) and table != "scene":
                out.append(f'[{table}."{name}"]')
                out += [f'"{k}" = {_toml_value(v)}' for k, v in entry.items()]
            else:
                continue
        if table == "scene":
            out.append("[scene]")
            out += [f'"{k}" = {_toml_value(v)}' for k, v in body.items()]
        out.append("")
    return "\n".join(out)


_scalars = st.one_of(st.integers(-10**20, 10**20), st.floats(allow_nan=True, allow_infinity=True),
                     st.text(max_size=12), st.booleans())
_values = st.one_of(_scalars, st.lists(_scalars, max_size=4), st.dictionaries(st.text(max_size=5), _scalars,
                                                                                max_size=3))


@st.composite
def _mutated_scene(draw):
    import copy

    data = copy.deepcopy(_BASE)
    for _ in range(draw(st.integers(1, 3))):
        table = draw(st.sampled_from(list(data)))
        if table == "scene":
            entry = data["scene"]
        else:
            entry = data[table][draw(st.sampled_from(list(data[table])))]
        keys = list(entry) + ["bogus"]
        key = draw(st.sampled_from(keys))
        action = draw(st.sampled_from(["replace", "replace", "delete", "nested"]))
        if action == "delete" and key in entry:
            del entry[key]
        elif action == "nested" and isinstance(entry.get(key), dict):
            sub = entry[key]
            sk = draw(st.sampled_from(list(sub) + ["bogus"]))
            sub[sk] = draw(_values)
        else:
            entry[key] = draw(_values)
    return data


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("byo")
    v, f = capsule(length=200.0, radius=15.0, n_around=16, n_along=20)
    trimesh.Trimesh(v + [0, 0, 120.0], f).export(d / "upper.stl")
    trimesh.Trimesh(v - [0, 0, 120.0], f).export(d / "lower.stl")
    mv, mf = capsule(length=180.0, radius=8.0, n_around=24, n_along=40)
    trimesh.Trimesh(mv + [30.0, 0, 0], mf).export(d / "muscle.stl")
    return d


def test_the_unmutated_scene_is_valid(scene_dir, capsys):
    """The base of the generated scenes loads (so the property below tests mutations, not a typo)."""
    p = scene_dir / "base.toml"
    p.write_text(_toml(_BASE))
    assert main(["scene", "info", str(p)]) == 0, capsys.readouterr().err


@SETTINGS
@given(data=_mutated_scene())
def test_generated_scenes_give_a_result_or_one_error_line(scene_dir, capsys, data):
    """`scene info` on a mutated scene: exit 0 or one error line (exit 2); the inputs unchanged."""
    p = scene_dir / "gen.toml"
    p.write_text(_toml(data))
    inputs = [p, scene_dir / "upper.stl", scene_dir / "lower.stl", scene_dir / "muscle.stl"]
    before = _digest(inputs)
    rc = main(["scene", "info", str(p)])
    _check(capsys, rc, before, inputs)


@SETTINGS
@given(raw=st.binary(max_size=400))
def test_random_bytes_as_a_scene_or_config(scene_dir, capsys, raw):
    """Random bytes as a scene and as a --config file: one error line, never a traceback (the run is
    given a sweep no scene has, so that a config that happens to be valid stops before any work)."""
    p = scene_dir / "raw.toml"
    p.write_bytes(raw)
    before = _digest([p])
    _check(capsys, main(["scene", "info", str(p)]), before, [p])
    rc = main(["run", "--config", str(p), "--sweeps", "no_such_sweep", "-o", str(scene_dir / "never.h5")])
    assert rc == 2
    _check(capsys, rc, before, [p])
    assert not (scene_dir / "never.h5").exists()


# ------------------------------------------------------------------------------------------ meshes

@st.composite
def _mesh_file(draw, folder):
    v, f = capsule(length=100.0, radius=10.0, n_around=12, n_along=16)
    v = v.copy()
    f = f.copy()
    kind = draw(st.sampled_from(["scale", "offset", "flip_some", "drop_faces", "noise", "duplicate", "nan", "ok"]))
    rng = np.random.default_rng(draw(st.integers(0, 2**31)))
    if kind == "scale":
        v *= draw(st.sampled_from([1e-6, 1e-3, 1e3, 1e6, 1e12]))
    elif kind == "offset":
        v += draw(st.sampled_from([1e3, 1e6, 1e10, -1e15]))
    elif kind == "flip_some":
        k = rng.random(len(f)) < draw(st.floats(0.0, 1.0))
        f[k] = f[k][:, ::-1]
    elif kind == "drop_faces":
        f = f[rng.random(len(f)) > draw(st.floats(0.0, 0.2))]
    elif kind == "noise":
        v += rng.normal(0, draw(st.floats(0.0, 20.0)), v.shape)
    elif kind == "duplicate":
        f = np.vstack([f, f[: draw(st.integers(0, len(f)))]])
    elif kind == "nan":
        v[rng.integers(len(v))] = draw(st.sampled_from([np.nan, np.inf, 1e30]))
    ext = draw(st.sampled_from([".stl", ".obj", ".ply", ".off"]))
    p = folder / f"m{ext}"
    if len(f) == 0:
        p.write_bytes(b"")
    else:
        trimesh.Trimesh(v, f, process=False).export(p)
    if draw(st.booleans()) and ext == ".stl":  # truncate
        data = p.read_bytes()
        p.write_bytes(data[: draw(st.integers(0, len(data)))])
    return p


@pytest.fixture(scope="module")
def mesh_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("meshes")


@SETTINGS
@given(st.data())
def test_generated_meshes_give_a_result_or_one_error_line(mesh_dir, capsys, data):
    """`preprocess` on damaged, scaled, offset, flipped, noisy or truncated meshes: a result or one
    error line; the mesh file unchanged."""
    p = data.draw(_mesh_file(mesh_dir))
    before = _digest([p])
    out = mesh_dir / "o.h5"
    rc = main(["preprocess", str(p), "--units", "mm", "--origin", "end:min:8", "--insertion", "end:max:8",
               "--n-fibres", "9", "--n-slices", "5", "-o", str(out), "-q"])
    _check(capsys, rc, before, [p])
