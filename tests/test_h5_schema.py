"""The HDF5 schema is data: docs/hdf5.md holds exactly its tables, and written files follow it."""

from pathlib import Path

import h5py
import numpy as np

from warpmuscle.h5 import FORMAT_VERSION, schema

DOC = Path(__file__).resolve().parents[1] / "docs" / "hdf5.md"


def _doc_tables() -> list[str]:
    """Every Markdown table of the document, as text."""
    tables, cur = [], []
    for line in DOC.read_text().splitlines() + [""]:
        if line.startswith("|"):
            cur.append(line)
        elif cur:
            tables.append("\n".join(cur))
            cur = []
    return tables


def test_docs_hold_exactly_the_schema_tables():
    """Each file kind's table in docs/hdf5.md is the one the schema renders, and there is no other."""
    tables = _doc_tables()
    rendered = [schema.markdown(kind) for kind in schema.SCHEMA]
    for kind, table in zip(schema.SCHEMA, rendered):
        assert table in tables, f"docs/hdf5.md: the {kind} table differs from warpmuscle.h5.schema (regenerate it)"
    assert len(tables) == len(rendered), "docs/hdf5.md has a table the schema does not define"
    assert f'format_version = "{FORMAT_VERSION}"` (current)' in DOC.read_text()


def test_docs_table_check_catches_a_drift(monkeypatch):
    """The check above fails when the schema changes and the document does not."""
    e = schema.SCHEMA["run"][1]
    changed = schema.Dataset(e.path, e.dims, "deg", e.meaning)
    monkeypatch.setitem(schema.SCHEMA, "run", (schema.SCHEMA["run"][0], changed) + schema.SCHEMA["run"][2:])
    assert schema.markdown("run") not in _doc_tables()


def _pattern(path: str, kind: str):
    """The schema dataset entry a concrete dataset path matches (names stand for the placeholders)."""
    parts = path.split("/")
    for e in schema.SCHEMA[kind]:
        if isinstance(e, schema.Dataset):
            pat = e.path.split("/")
            if len(pat) == len(parts) and all(p.startswith("<") or p == q for p, q in zip(pat, parts)):
                return e
    return None


def test_a_preprocessing_file_follows_the_schema(tmp_path):
    """Every dataset of a written preprocessing file is in the schema with its unit and dims, and
    every schema dataset is in the file."""
    import importlib

    P = importlib.import_module("warpmuscle.preprocess")  # (warpmuscle.preprocess is also the function)
    from warpmuscle.examples import EXAMPLE_ATTACHMENTS, example_muscle

    res = P.preprocess(example_muscle(), EXAMPLE_ATTACHMENTS["origin"], EXAMPLE_ATTACHMENTS["insertion"],
                       P.PreprocessParams(n_fibres=9, n_slices=5))
    path = tmp_path / "p.h5"
    P.save_preprocessed(res, path)
    seen = set()
    with h5py.File(path, "r") as h5:
        assert h5.attrs["format"] == schema.FORMATS["preprocess"] and h5.attrs["format_version"] == FORMAT_VERSION

        def check(name, obj):
            if isinstance(obj, h5py.Dataset):
                e = _pattern(name, "preprocess")
                assert e is not None, name
                assert obj.attrs["unit"] == e.unit and tuple(obj.attrs["dims"]) == e.dims, name
                seen.add(e.path)

        h5.visititems(check)
    assert seen == {e.path for e in schema.SCHEMA["preprocess"] if isinstance(e, schema.Dataset)}
    back = P.load_preprocessed(path)
    np.testing.assert_array_equal(back.fibre_nodes, res.fibre_nodes)
    np.testing.assert_array_equal(back.network.springs, res.network.springs)


def test_source_digest_follows_the_code_only(tmp_path):
    """The caches' code version changes with any Python source and with nothing else: an edit of a
    module or a new module changes it, a Markdown or TOML file does not, nor does byte code."""
    from warpmuscle.h5.common import code_version, source_digest

    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "a.py").write_text("x = 1\n")
    (pkg / "sub" / "b.py").write_text("y = 2\n")
    base = source_digest([pkg])
    assert source_digest([pkg]) == base
    (pkg / "notes.md").write_text("docs\n")
    (pkg / "scene.toml").write_text("[scene]\n")
    (pkg / "__pycache__").mkdir()
    (pkg / "__pycache__" / "a.cpython-311.py").write_text("cached\n")
    assert source_digest([pkg]) == base
    (pkg / "sub" / "b.py").write_text("y = 3\n")
    edited = source_digest([pkg])
    assert edited != base
    (pkg / "c.py").write_text("")
    assert source_digest([pkg]) not in (base, edited)
    (pkg / "c.py").unlink()
    assert source_digest([pkg]) == edited
    # a file moved between folders, or the library versions, change it too
    (pkg / "sub" / "b.py").rename(pkg / "b.py")
    assert source_digest([pkg]) != edited
    assert source_digest([pkg], "warp-lang=1.0") != source_digest([pkg], "warp-lang=1.1")
    # the parts that compute nothing cached are left out when asked: an edit there keeps the digest
    (pkg / "bench").mkdir()
    (pkg / "bench" / "timing.py").write_text("t = 1\n")
    (pkg / "plots.py").write_text("p = 1\n")
    kept = source_digest([pkg], exclude=("bench", "plots.py"))
    (pkg / "bench" / "timing.py").write_text("t = 2\n")
    (pkg / "plots.py").write_text("p = 2\n")
    assert source_digest([pkg], exclude=("bench", "plots.py")) == kept
    assert source_digest([pkg]) != source_digest([pkg], exclude=("bench", "plots.py"))
    (pkg / "benchmark.py").write_text("b = 1\n")  # a prefix of a name is not the name
    assert source_digest([pkg], exclude=("bench", "plots.py")) != kept
    # a root that is one file is that file's name and bytes
    (pkg / "single.py").write_text("s = 1\n")
    one = source_digest([pkg / "single.py"])
    assert source_digest([pkg / "single.py"]) == one
    (pkg / "single.py").write_text("s = 2\n")
    assert source_digest([pkg / "single.py"]) != one
    # other suffixes when asked (the scenes' TOML files for the benchmark cells)
    toml_only = source_digest([pkg], suffixes=(".toml",))
    (pkg / "scene.toml").write_text("[scene]\nname = 'x'\n")
    assert source_digest([pkg], suffixes=(".toml",)) != toml_only
    v = code_version()
    assert v.split("+")[0] and len(v.split("+")[1]) == 12
