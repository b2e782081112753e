"""Where the MyoSuite leg comes from: the installed ``myo-sim`` package's files, the composed
top-level MJCF (``myo-sim`` ships the leg only as fragments) and the compiled MuJoCo model.

Part of :mod:`warpmuscle.myosuite` (read its docstring for what was found in the model).
"""

from __future__ import annotations

import functools
import hashlib
import os
import tempfile
from pathlib import Path

from ..errors import WarpMuscleError

__all__ = ["MyoSuiteUnavailable", "MyoSuiteModelError", "models_dir", "mesh_dir", "model_xml", "model_path",
           "load_mujoco_model"]


class MyoSuiteUnavailable(WarpMuscleError, ImportError):
    """``myo-sim`` or ``mujoco`` is not installed (the message names the pip package)."""


class MyoSuiteModelError(WarpMuscleError):
    """The installed MyoSuite model lacks a body, joint, tendon or mesh this module expects."""


_FRAGMENTS = ("myolegs_assets.xml", "myolegs_tendon.xml", "myolegs_muscle.xml", "myolegs_chain.xml")


def _mujoco():
    try:
        import mujoco
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise MyoSuiteUnavailable(f"the MyoSuite leg needs MuJoCo's Python bindings: pip install mujoco ({e})") from e
    return mujoco


def models_dir() -> Path:
    """Folder of the MJCF models of the installed ``myo-sim`` package.

    Returns
    -------
    pathlib.Path
        ``.../site-packages/myo_sim/models``.

    Raises
    ------
    MyoSuiteUnavailable
        If ``myo-sim`` is not installed (``pip install myo-sim``) or lacks the leg fragments.
    """
    try:
        import myo_sim
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise MyoSuiteUnavailable(f"the MyoSuite leg model needs the myo-sim package: pip install myo-sim ({e})") from e
    root = Path(getattr(myo_sim, "MODELS_DIR", Path(myo_sim.__file__).resolve().parent / "models"))
    missing = [f for f in _FRAGMENTS if not (root / "leg" / "assets" / f).is_file()]
    if missing:
        raise MyoSuiteUnavailable(f"myo-sim at {root} lacks the leg model files {missing}; "
                                  "install a myo-sim release that ships them: pip install -U myo-sim")
    return root


def mesh_dir() -> Path:
    """Folder of the bone meshes (STL) of the installed ``myo-sim``, e.g. ``r_femur.stl``.

    Returns
    -------
    pathlib.Path
        ``.../myo_sim/models/meshes``.
    """
    return models_dir() / "meshes"


def model_xml() -> str:
    """MJCF text of the composed two-leg model (pelvis fixed; meshes, tendons, muscles, knee couplings).

    Returns
    -------
    str
        A ``<mujoco>`` document that ``<include>``s the four myo-sim leg fragments by absolute path,
        with ``meshdir`` set to :func:`models_dir`.
    """
    root = models_dir()
    a = root / "leg" / "assets"
    inc = lambda f: f'<include file="{(a / f).as_posix()}"/>'  # noqa: E731
    return "\n".join([
        '<mujoco model="warpmuscle_myolegs">',
        "  <!-- composed by warpmuscle.myosuite from the myo-sim leg fragments; pelvis fixed in the world -->",
        f'  <compiler angle="radian" meshdir="{root.as_posix()}" texturedir="{root.as_posix()}"/>',
        "  " + inc("myolegs_assets.xml"),
        "  " + inc("myolegs_tendon.xml"),
        "  " + inc("myolegs_muscle.xml"),
        "  <worldbody>",
        "    " + inc("myolegs_chain.xml"),
        "  </worldbody>",
        "</mujoco>",
        "",
    ])


def _cache_dir() -> Path:
    env = os.environ.get("WARPMUSCLE_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "warpmuscle"


def model_path() -> Path:
    """Path of the MJCF leg model built from the installed ``myo-sim``.

    ``myo-sim`` ships the leg only as fragments (``leg/assets/myolegs_{assets,chain,tendon,muscle}.xml``)
    that its Python composer assembles in memory; this writes the top-level file of
    :func:`model_xml` once (into ``$WARPMUSCLE_CACHE_DIR``, else ``~/.cache/warpmuscle``, else the
    temporary folder) so that ``mujoco.MjModel.from_xml_path(model_path())`` loads the leg.

    Returns
    -------
    pathlib.Path
        The composed MJCF file; its name carries a hash of its text, so each myo-sim install gets
        its own.
    """
    text = model_xml()
    name = f"myolegs-{hashlib.sha256(text.encode()).hexdigest()[:12]}.xml"
    for folder in (_cache_dir(), Path(tempfile.gettempdir()) / "warpmuscle"):
        p = folder / name
        try:
            if not p.is_file() or p.read_text() != text:
                folder.mkdir(parents=True, exist_ok=True)
                tmp = folder / f".{name}.{os.getpid()}"
                tmp.write_text(text)
                os.replace(tmp, p)
            return p
        except OSError:
            continue
    raise MyoSuiteModelError(f"cannot write the composed MyoSuite model {name} into {_cache_dir()} "
                             "or the temporary folder; set WARPMUSCLE_CACHE_DIR to a writable folder")


@functools.lru_cache(maxsize=1)
def _cached_model():
    mujoco = _mujoco()
    path = model_path()
    try:
        return mujoco.MjModel.from_xml_path(str(path))
    except Exception as e:  # mujoco raises ValueError with the compiler's message
        raise MyoSuiteModelError(f"MuJoCo cannot compile the MyoSuite leg model {path}: {e}") from e


def load_mujoco_model():
    """The compiled MuJoCo model of :func:`model_path` (compiled once, then shared).

    Returns
    -------
    mujoco.MjModel
        Treat it as read-only; make your own ``mujoco.MjData(model)``.
    """
    return _cached_model()


def _name(m, objtype, i) -> str:
    return _mujoco().mj_id2name(m, objtype, int(i))


def _id(m, objtype, name: str, what: str) -> int:
    mujoco = _mujoco()
    i = mujoco.mj_name2id(m, objtype, name)
    if i < 0:
        raise MyoSuiteModelError(f"the MyoSuite leg model has no {what} '{name}'")
    return i
