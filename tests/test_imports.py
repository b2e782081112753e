"""Every module of the package imports alone, in a fresh interpreter (no import circles, no module
that only works after another was imported). The package is walked with pkgutil, so modules added
later are covered too."""

import importlib
import pkgutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _listed_packages() -> list[str]:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]


def _modules() -> list[str]:
    """Every module of every package pyproject.toml lists (some live outside warpmuscle/ through
    package-dir: kernels/, scenes/)."""
    import warpmuscle

    packages = _listed_packages()
    names = set(packages) | {i.name for i in pkgutil.walk_packages(warpmuscle.__path__, "warpmuscle.")}
    for pkg in packages:
        mod = importlib.import_module(pkg)
        for info in pkgutil.iter_modules(mod.__path__, pkg + "."):
            if not info.name.endswith("__main__"):
                names.add(info.name)
    return sorted(n for n in names if not n.endswith(".__main__"))  # __main__ runs the command line


def test_the_walk_finds_the_package():
    """The walk sees subpackages and their modules (else the test below would check nothing)."""
    names = _modules()
    for expected in ("warpmuscle.cli", "warpmuscle.cli.run", "warpmuscle.h5.run", "warpmuscle.grid.execute",
                     "warpmuscle.preprocess.types", "warpmuscle.kernels.softbody", "warpmuscle.scenes"):
        assert expected in names, expected
    assert len(names) > 40
    import warpmuscle

    found = {i.name for i in pkgutil.walk_packages(warpmuscle.__path__, "warpmuscle.") if i.ispkg}
    missing = found - set(_listed_packages())
    assert not missing, f"subpackages missing from pyproject.toml [tool.setuptools] packages: {sorted(missing)}"


def _import_alone(name: str):
    p = subprocess.run([sys.executable, "-c", f"import {name}"], capture_output=True, text=True, timeout=300)
    return name, p.returncode, p.stderr.strip()


def test_every_module_imports_alone():
    """One fresh interpreter per module (a few at a time): each import succeeds."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=4) as ex:
        results = list(ex.map(_import_alone, _modules()))
    failed = {n: (err.splitlines()[-1] if err else f"exit {rc}") for n, rc, err in results if rc != 0}
    assert not failed, failed
