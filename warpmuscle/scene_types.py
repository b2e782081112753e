"""The value types of the scene TOML, checked before a scene is interpreted, so that a wrong type
(``mesh = 42``, ``keep_largest = "no"``, ``n_fibres = 16.5``, ``step_deg = inf``, an attachment
``body = [...]`` where a name is expected) is one clear error naming the file, the key and the value
instead of a traceback or a silently wrong reading. Keys this table does not know are left to the
scene loader (which refuses unknown keys with the nearest known one)."""

from __future__ import annotations

import dataclasses
import math

__all__ = ["check_scene_types", "MAX_SWEEP_FRAMES"]

#: most frames one sweep may have (a step_deg of 1e-9 would ask for 1e11 frames)
MAX_SWEEP_FRAMES = 20000


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _num(v):
    return None if _is_num(v) else "a finite number"


def _pos(v):
    return None if _is_num(v) and v > 0 else "a positive finite number"


def _nonneg(v):
    return None if _is_num(v) and v >= 0 else "a finite number >= 0"


def _int(v):
    return None if isinstance(v, int) and not isinstance(v, bool) else "an integer"


def _str(v):
    return None if isinstance(v, str) else "a string"


def _name(v):
    return None if isinstance(v, str) and v else "a name (a non-empty string)"


def _bool(v):
    return None if isinstance(v, bool) else "true or false"


def _table(v):
    return None if isinstance(v, dict) else "a table"


def _vec(n):
    def check(v):
        ok = isinstance(v, list) and len(v) == n and all(_is_num(x) for x in v)
        return None if ok else f"a list of {n} finite numbers"
    return check


def _vec_or_table(n):
    def check(v):
        return None if isinstance(v, dict) or _vec(n)(v) is None else f"a list of {n} finite numbers or a table"
    return check


def _nums(v):
    return None if isinstance(v, list) and all(_is_num(x) for x in v) else "a list of finite numbers"


def _tables(v):
    return None if isinstance(v, list) and all(isinstance(x, dict) for x in v) else "a list of tables"


def _tables_or_auto(v):
    return None if v == "auto" or _tables(v) is None else 'a list of tables or "auto"'


def _names(v):
    ok = isinstance(v, str) and v or (isinstance(v, list) and v and all(isinstance(x, str) and x for x in v))
    return None if ok else "a name or a list of names"


def _ids(v):
    ok = (isinstance(v, str) and v.startswith("@")) or (
        isinstance(v, list) and all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in v))
    return None if ok else "a list of vertex ids (integers >= 0) or \"@FILE\""


def _units(v):
    return None if v in ("m", "mm") else "\"m\" or \"mm\""


def _param_checks() -> dict:
    from .preprocess.types import PreprocessParams

    out = {}
    for f in dataclasses.fields(PreprocessParams):
        t = type(f.default)
        out[f.name] = {int: _int, float: _num, bool: _bool, str: _str}.get(t, lambda v: None)
    return out


_ATTACH = {"body": _names, "bone_distance": _pos, "end_fraction": _pos, "path_end": _str, "ids": _ids,
           "point": _vec(3), "radius": _nonneg, "end": _str, "distance": _pos, "axis": _vec(3), "units": _units}


def _schema() -> dict:
    params = _param_checks()
    return {
        "scene": {"name": _str, "description": _str, "units": _units, "builder": _str, "credits": _str},
        "builder": None,  # the builder checks its own options
        "bodies.*": {"mesh": _str, "units": _units, "parent": _name, "pos": _vec(3), "quat": _vec(4),
                     "mesh_frame": _str, "keep_largest": _bool, "repair": _bool},
        "joints.*": {"body": _name, "type": _str, "axis": _vec_or_table(3), "anchor": _vec_or_table(3),
                     "range_deg": _vec(2), "range": _vec(2), "coupled_to": _name, "polynomial": _nums},
        "sweeps.*": {"joint": _name, "range_deg": _vec(2), "step_deg": _pos},
        "muscles.*": {"mesh": _str, "units": _units, "keep_largest": _bool, "repair": _bool, "generator": _table,
                      "origin": _table, "insertion": _table, "via_points": _tables_or_auto, "path": _tables, **params},
        "muscles.*.origin": _ATTACH,
        "muscles.*.insertion": _ATTACH,
        "defaults": params,
    }


def check_scene_types(data: dict, err) -> None:
    """Check the parsed scene TOML ``data``; ``err(where, message)`` returns the exception to raise."""
    if not isinstance(data, dict):
        raise err("top level", "must be a table")
    schema = _schema()
    for top in ("scene", "defaults"):
        if top in data:
            _check_table(data[top], schema[top], f"[{top}]", err)
    for top in ("bodies", "joints", "sweeps", "muscles"):
        if top not in data:
            continue
        if not isinstance(data[top], dict):
            raise err(f"[{top}]", "must be a table of named tables")
        for name, entry in data[top].items():
            where = f"[{top}.{name}]"
            if not isinstance(entry, dict):
                raise err(where, f"must be a table, got {entry!r}")
            _check_table(entry, schema[f"{top}.*"], where, err)
            if top == "muscles":
                for side in ("origin", "insertion"):
                    if isinstance(entry.get(side), dict):
                        _check_table(entry[side], schema[f"muscles.*.{side}"], f"{where}.{side}", err)
            if top == "sweeps" and isinstance(entry.get("range_deg"), list) and _vec(2)(entry["range_deg"]) is None \
                    and _is_num(entry.get("step_deg", 1.0)) and entry.get("step_deg", 1.0) > 0:
                lo, hi = entry["range_deg"]
                n = abs(hi - lo) / entry.get("step_deg", 1.0) + 1
                if n > MAX_SWEEP_FRAMES:
                    raise err(f"{where}.step_deg", f"{entry.get('step_deg', 1.0)!r} over [{lo:g}, {hi:g}] deg gives "
                                                   f"{n:.3g} frames (at most {MAX_SWEEP_FRAMES}): use a larger step")


def _check_table(table, checks, where, err) -> None:
    if checks is None:
        return
    if not isinstance(table, dict):
        raise err(where, f"must be a table, got {table!r}")
    for key, value in table.items():
        check = checks.get(key)
        if check is None:
            continue  # unknown keys: the loader names them with a suggestion
        want = check(value)
        if want is not None:
            raise err(f"{where}.{key}", f"must be {want}, got {_show(value)}")


def _show(v) -> str:
    text = repr(v)
    return text if len(text) <= 80 else text[:77] + "..."
