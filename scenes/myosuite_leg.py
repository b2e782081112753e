"""Builder of the ``lower_limb`` scene: bones, joints and muscle paths of the MyoSuite leg.

Bones and kinematics come from PyPI ``myo-sim`` (Apache-2.0; its bone meshes are OpenSim
gait2392's, CC BY 3.0) read with ``mujoco`` (:mod:`warpmuscle.myosuite`), so bone poses equal
MuJoCo's, knee couplings included. Eight thesis muscles have MyoSuite paths; inferior gemellus,
pectineus and quadratus femoris take their origin and insertion from gait2392's path points
(same pelvis and femur frames; see :data:`warpmuscle.myosuite.GAIT2392_MUSCLES`).

Muscle surfaces are generated: a fusiform tube along the path, of volume ``F_max * L_opt / sigma``
with the specific tension of the model the strength came from: 60 N/cm^2 for MyoSuite's muscles
(Rajagopal et al. 2016 scaled forces with 60 N/cm^2) and 25 N/cm^2 for gait2392's (Delp 1990).
``L_opt`` of the MyoSuite muscles is MuJoCo's derived optimal length; for bflh, piri and recfem the
model's normalised length range is exactly the (0.1, 1.8) bound, so their L_opt and volumes are
doubtful (recfem comes out at 629 cm^3, about twice MRI volumes); ``scene info`` prints every
volume. The study compares action lines on the same surface, so volume only sets the thickness.
"""

from __future__ import annotations

import numpy as np

from ..errors import WarpMuscleError, suggest
from ..myosuite import load_leg
from ..preprocess.pipeline import PreprocessParams
from ..scene import BodySpec, MuscleSpec

SIGMA = {"myosuite": 0.60e6, "gait2392": 0.25e6}  #: specific tension [Pa] by source model

THESIS_MUSCLES = ["bflh_r", "bfsh_r", "grac_r", "psoas_r", "iliacus_r", "gem_r", "pect_r", "piri_r",
                  "quad_fem_r", "recfem_r", "sart_r"]


def _generator_options(options: dict, ctx, bodies) -> tuple:
    """The generated surfaces' options, checked: whole numbers of vertices around and along (a
    muscle needs at least a hexagon and 8 sections), a clearance from the bones of 0-20 mm [m], a
    tendon radius ratio in (0, 1], hold_via_points and through_via_points true or false (the tube's
    centre line put back through the via points its smoothing left outside the tube; false: the
    smoothed line, which left the sartorius's tibia via points 11-14 mm outside its tendon); and
    sesamoid_bodies, a list of the leg's bodies (default: its patella). Returns (generator options,
    sesamoid bodies). A muscle with a via point on a sesamoid bone (one inside its tendon: the
    patella in the quadriceps tendon) gets it as its ``MuscleSpec.sesamoid_bodies``: held there by
    its whole section, fibres included; at any other via point (retinacula, ligaments) by the
    surface nearest the point."""
    import math

    def integer(key, default, least):
        v = options.get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not float(v).is_integer() or v < least:
            raise ctx.err(f"[builder] {key}", f"must be a whole number >= {least}, got {v!r}")
        return int(v)

    def number(key, default, ok, what):
        v = options.get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not ok(v):
            raise ctx.err(f"[builder] {key}", f"must be {what}, got {v!r}")
        return float(v)

    def flag(key):
        v = options.get(key, True)
        if not isinstance(v, bool):
            raise ctx.err(f"[builder] {key}", f"must be true or false, got {v!r}")
        return v

    hold, through = flag("hold_via_points"), flag("through_via_points")
    side = options.get("side", "r")
    ses = options.get("sesamoid_bodies", [b for b in (f"patella_{side}",) if b in bodies])
    if not isinstance(ses, list) or not all(isinstance(b, str) for b in ses):
        raise ctx.err("[builder] sesamoid_bodies", f"must be a list of body names, got {ses!r}")
    for b in ses:
        if b not in bodies:
            raise ctx.err("[builder] sesamoid_bodies", f"unknown body '{b}'{suggest(b, bodies)}")
    return {"n_around": integer("n_around", 24, 6), "n_along": integer("n_along", 48, 8),
            "clearance": number("clearance", 0.001, lambda v: 0 <= v <= 0.02, "a distance in [0, 0.02] m"),
            "tendon_radius_ratio": number("tendon_radius_ratio", 0.25, lambda v: 0 < v <= 1, "in (0, 1]"),
            "hold_via_points": hold, "through_path": through}, tuple(ses)


def build(options: dict, ctx) -> dict:
    """The scene parts of the MyoSuite leg (see the module docstring); ``options`` is the scene's
    ``[builder]`` table, ``ctx`` the loader's context (``ctx.keys``, ``ctx.err``)."""
    allowed = {"side", "muscles", "n_around", "n_along", "clearance", "tendon_radius_ratio", "hold_via_points",
               "through_via_points", "sesamoid_bodies"}
    ctx.keys(options, allowed, "[builder]")
    side = options.get("side", "r")
    try:
        leg = load_leg(side)
    except WarpMuscleError as exc:
        raise ctx.err("[builder]", str(exc)) from None
    bodies = {}
    for name, b in leg.skeleton.bodies.items():
        meshes = leg.meshes.get(name, [])

        def loader(meshes=meshes):
            vs, fs, off = [], [], 0
            for bm in meshes:
                v, f = bm.load()
                vs.append(v)
                fs.append(f + off)
                off += len(v)
            return np.concatenate(vs), np.concatenate(fs)

        bodies[name] = BodySpec(name=name, mesh=", ".join(str(m.file.name) for m in meshes) or None,
                                units="m", parent=b.parent, pos=b.pos, quat=b.quat, mesh_frame="body",
                                loader=loader if meshes else None, repair=True)
    names = options.get("muscles", [m.replace("_r", f"_{side}") for m in THESIS_MUSCLES])
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise ctx.err("[builder] muscles", f"must be a list of muscle names, got {names!r}")
    gen_opts, sesamoids = _generator_options(options, ctx, leg.skeleton.bodies)
    muscles = {}
    for name in names:
        if name not in leg.muscles:
            raise ctx.err("[builder] muscles", f"unknown muscle '{name}'{suggest(name, leg.muscles)}")
        mp = leg.muscles[name]
        path = [(p.body, np.asarray(p.pos, float)) for p in mp.points]
        gen = {"kind": "fusiform", "volume": mp.volume(SIGMA[mp.source]), **gen_opts}
        muscles[name] = MuscleSpec(
            name=name, origin_body=path[0][0], insertion_body=path[-1][0],
            origin={"path_end": "origin", "units": "m"}, insertion={"path_end": "insertion", "units": "m"},
            params=PreprocessParams(), generator=gen, path=path, via_points=path[1:-1], source=mp.source,
            wrapping=list(mp.wrap_geoms),
            sesamoid_bodies=tuple(b for b in sesamoids if any(vb == b for vb, _ in path[1:-1])))
    joints = list(leg.skeleton.joints.values())
    credits = ("Bones, joints and muscle paths: MyoSuite leg (myo-sim, Apache-2.0), after Rajagopal et al. "
               "2016; bone meshes: OpenSim gait2392 (CC BY 3.0); gem/pect/quad_fem paths: OpenSim gait2392.")
    return {"bodies": bodies, "joints": joints, "muscles": muscles, "credits": credits}
