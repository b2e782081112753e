"""Bone landmarks from surface meshes, and repair of open meshes.

Joint centres and axes are measured on the bone meshes themselves, so that a scene built from
segmented data needs no hand-picked landmark:

- :func:`fit_sphere`: least-squares sphere (algebraic fit, then geometric refinement);
- :func:`femoral_head_centre`: the hip joint centre as the centre of the sphere fitted to the
  femoral head, whose vertices are picked automatically;
- :func:`knee_axis`: the femoral flexion axis as the line through the centres of spheres fitted to
  the two posterior condyles;
- :func:`femur_landmarks`: femoral head centre, greater and lesser trochanter, found on the femur's
  shape (the places where the hip muscles attach);
- :func:`acetabulum_centre`: the centre of the sphere fitted to the acetabulum of a hip bone (the
  socket's centre, to check a hip centre fitted on the femur);
- :func:`repair_mesh`: close the holes of an open or non-manifold mesh with MeshFix and say what
  changed and how far the surface moved.

Everything is in SI units (metres; angles given in degrees are converted at the boundary). Anatomical
directions are passed as vectors in the mesh's frame; the defaults are those of the right femur in
the two data sets of ``../shared/data`` (+x towards the subject's left, so medial for a right bone;
+y posterior; +z superior, i.e. proximal for the femur).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from .errors import MeshError, ParameterError
from .preprocess.mesh import Mesh, clean_mesh, edge_topology

__all__ = [
    "fit_sphere",
    "vertex_normals",
    "surface_distance",
    "femoral_head_centre",
    "knee_axis",
    "femur_landmarks",
    "acetabulum_centre",
    "hip_bone_landmarks",
    "tibia_landmarks",
    "fibula_landmarks",
    "LANDMARK_FINDERS",
    "repair_mesh",
]


# --------------------------------------------------------------------------------------------------
# sphere fit
# --------------------------------------------------------------------------------------------------

def fit_sphere(points, *, refine: bool = True):
    """Least-squares sphere through points.

    First the algebraic (linear) fit: ``|p|^2 = 2 c.p + (r^2 - |c|^2)`` solved for ``c`` and
    ``r^2 - |c|^2`` by linear least squares (Kasa's method). Then, if ``refine``, the geometric fit:
    the centre and radius minimising ``sum_i (|p_i - c| - r)^2``, by Levenberg-Marquardt
    (:func:`scipy.optimize.least_squares`) from the algebraic solution. Both are computed on points
    centred at their mean and scaled to unit RMS spread, for conditioning. Exact data give the exact
    sphere (to rounding).

    Parameters
    ----------
    points : (n, 3) array_like
        Points on (or near) the sphere, n >= 4, not all on one plane or circle.
    refine : bool, optional
        Run the geometric refinement (default). Without it the algebraic fit is returned, which is
        biased towards smaller spheres when the points cover a small cap with noise.

    Returns
    -------
    centre : (3,) ndarray
        Sphere centre, in the units of ``points``.
    radius : float
        Sphere radius.
    rms_residual : float
        Root mean square of the geometric residuals ``|p_i - c| - r``.

    Raises
    ------
    ParameterError
        Fewer than 4 points, non-finite points, or points that do not determine a sphere (all on a
        plane).
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ParameterError(f"fit_sphere: points must have shape (n, 3), got {p.shape}")
    if len(p) < 4:
        raise ParameterError(f"fit_sphere: need at least 4 points, got {len(p)}")
    if not np.isfinite(p).all():
        raise ParameterError("fit_sphere: points contain NaN or infinite values")
    mu = p.mean(axis=0)
    q = p - mu
    s = float(np.sqrt((q * q).sum(axis=1).mean()))
    if s == 0.0:
        raise ParameterError("fit_sphere: all points coincide")
    q /= s
    a = np.column_stack([2.0 * q, np.ones(len(q))])
    b = (q * q).sum(axis=1)
    x, _, rank, sv = np.linalg.lstsq(a, b, rcond=None)
    if rank < 4 or sv[-1] < 1e-9 * sv[0]:
        raise ParameterError("fit_sphere: the points lie on a plane (or a line) and determine no sphere")
    c = x[:3]
    r2 = x[3] + c @ c
    if r2 <= 0:
        raise ParameterError("fit_sphere: the algebraic fit gave no real sphere")
    r = np.sqrt(r2)
    if refine:
        def resid(z):
            return np.linalg.norm(q - z[:3], axis=1) - z[3]

        def jac(z):
            d = q - z[:3]
            dist = np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
            return np.column_stack([-d / dist, -np.ones(len(q))])

        sol = least_squares(resid, np.append(c, r), jac=jac, method="lm",
                            xtol=1e-15, ftol=1e-15, gtol=1e-15)
        c, r = sol.x[:3], abs(sol.x[3])
    res = np.linalg.norm(q - c, axis=1) - r
    return mu + s * c, float(s * r), float(s * np.sqrt(np.mean(res * res)))


# --------------------------------------------------------------------------------------------------
# mesh helpers
# --------------------------------------------------------------------------------------------------

def vertex_normals(mesh: Mesh) -> np.ndarray:
    """Area-weighted unit vertex normals, oriented outwards.

    Each vertex gets the sum of the (area-weighted) normals of its faces. If the mesh's signed volume
    is negative (faces wound inwards), all normals are flipped so that they point out of the solid.

    Parameters
    ----------
    mesh : Mesh
        A consistently wound triangle mesh.

    Returns
    -------
    (n, 3) ndarray
        Unit normals (zero for a vertex whose faces' normals cancel).
    """
    v, f = mesh.vertices, mesh.faces
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # 2 x area x unit normal
    n = np.stack([np.bincount(f.reshape(-1), weights=np.repeat(fn[:, k], 3), minlength=len(v))
                  for k in range(3)], axis=1)
    if mesh.volume() < 0:
        n = -n
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)


def surface_distance(points, vertices, faces) -> np.ndarray:
    """Distance from each point to the closest point of a triangle surface (trimesh.proximity).

    Parameters
    ----------
    points : (k, 3) array_like
        Query points.
    vertices, faces : array_like
        The triangle surface.

    Returns
    -------
    (k,) ndarray
        Unsigned distances, in the units of the inputs.
    """
    import trimesh

    tm = trimesh.Trimesh(np.asarray(vertices, float), np.asarray(faces, np.int64), process=False)
    _, dist, _ = trimesh.proximity.closest_point(tm, np.asarray(points, float))
    return np.asarray(dist, dtype=np.float64)


def _unit(v, what: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.isfinite(v).all() or np.linalg.norm(v) == 0:
        raise ParameterError(f"{what} must be a non-zero 3-vector, got {v.tolist()}")
    return v / np.linalg.norm(v)


def _frame(proximal, medial, posterior=None):
    """Orthonormal anatomical directions: proximal, medial (orthogonalised), posterior (if given)."""
    up = _unit(proximal, "proximal")
    m = _unit(medial, "medial")
    m = m - (m @ up) * up
    if np.linalg.norm(m) < 0.5:
        raise ParameterError("medial must not be (nearly) parallel to proximal")
    um = m / np.linalg.norm(m)
    if posterior is None:
        return up, um
    q = _unit(posterior, "posterior")
    q = q - (q @ up) * up - (q @ um) * um
    if np.linalg.norm(q) < 0.5:
        raise ParameterError("posterior must not be (nearly) in the plane of proximal and medial")
    return up, um, q / np.linalg.norm(q)


def _sphere_inliers(v, n, centre, radius, candidates, tolerance, cos_max):
    """Candidates within ``tolerance * radius`` of the sphere whose normal points away from its centre."""
    d = v - centre
    dist = np.linalg.norm(d, axis=1)
    radial = np.einsum("ij,ij->i", n, d) / np.maximum(dist, 1e-300)
    return candidates & (np.abs(dist - radius) <= tolerance * radius) & (radial >= cos_max)


def _grow_sphere(v, n, start, candidates, *, tolerance, max_normal_angle, max_iter, min_vertices, what):
    """Fit a sphere to ``start``, then refit to its inliers among ``candidates`` until they settle."""
    if start.sum() < min_vertices:
        raise MeshError(f"{what}: only {int(start.sum())} vertices in the initial patch "
                        f"(need {min_vertices}); check the directions and sizes passed")
    centre, radius, rms = fit_sphere(v[start])
    cos_max = np.cos(np.radians(max_normal_angle))
    sel = start
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        new = _sphere_inliers(v, n, centre, radius, candidates, tolerance, cos_max)
        if new.sum() < min_vertices:
            raise MeshError(f"{what}: only {int(new.sum())} vertices lie on the fitted sphere "
                            f"(need {min_vertices}); check the directions and sizes passed")
        if np.array_equal(new, sel):
            converged = True
            break
        sel = new
        centre, radius, rms = fit_sphere(v[sel])
    idx = np.flatnonzero(sel)
    dirs = v[idx] - centre
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    mean_dir = dirs.mean(axis=0)
    mean_dir /= np.linalg.norm(mean_dir)
    cap = float(np.degrees(np.arccos(np.clip(dirs @ mean_dir, -1.0, 1.0)).max()))
    info = {"indices": idx, "n_vertices": len(idx), "rms_residual": rms, "iterations": it,
            "converged": converged, "cap_half_angle_deg": cap, "mean_direction": mean_dir}
    return centre, radius, info


# --------------------------------------------------------------------------------------------------
# hip: femoral head
# --------------------------------------------------------------------------------------------------

def femoral_head_centre(femur: Mesh, proximal=(0.0, 0.0, 1.0), medial=(1.0, 0.0, 0.0), *,
                        seed_radius: float = 0.03, tolerance: float = 0.05,
                        max_normal_angle: float = 30.0, max_iter: int = 50, min_vertices: int = 20):
    """Centre and radius of the femoral head, from a sphere fitted to automatically picked vertices.

    Selection rule:

    1. *Seed*: the vertex furthest along ``proximal + medial`` (unit vectors); on a femur this is the
       proximal-medial surface of the femoral head (the greater trochanter is lateral, the shaft
       distal).
    2. *Initial patch*: the vertices within ``seed_radius`` of the seed; a first sphere is fitted to
       them (:func:`fit_sphere`).
    3. *Refinement*: the head vertices are those whose distance to the centre differs from the radius
       by at most ``tolerance * radius`` and whose outward normal is within ``max_normal_angle`` of
       the direction from the centre (this drops the neck, which is inside the sphere and whose
       normals point sideways, and the fovea, which is a pit). The sphere is refitted to them, and
       this repeats until the set no longer changes (or ``max_iter`` passes).

    Parameters
    ----------
    femur : Mesh
        The femur surface [m]; closed or not, consistently wound.
    proximal, medial : array_like (3,)
        Proximal and medial directions in the mesh frame. Defaults: +z and +x, a right femur in a
        frame with +x towards the subject's left and +z superior (LHDL and BodyParts3D). For a left
        femur in the same frame, pass ``medial=(-1, 0, 0)``.
    seed_radius : float
        Radius [m] of the initial patch around the seed; about 1.3 head radii of an adult (default
        0.03 m).
    tolerance : float
        Largest distance from the sphere, as a fraction of its radius (default 0.05, about 1 mm).
    max_normal_angle : float
        Largest angle [deg] between a vertex normal and the radial direction (default 30).
    max_iter : int
        Most refinement passes.
    min_vertices : int
        Fewest vertices a fit may use; fewer is an error.

    Returns
    -------
    centre : (3,) ndarray
        Head centre [m] (the hip joint centre).
    radius : float
        Head radius [m].
    info : dict
        ``indices`` (the head vertices), ``n_vertices``, ``rms_residual`` [m], ``iterations``,
        ``converged``, ``cap_half_angle_deg`` (half-angle of the cone, about the mean direction, that
        holds the head vertices: how much of the sphere they cover), ``mean_direction`` and ``seed``
        (index of the seed vertex).

    Raises
    ------
    MeshError
        Too few vertices are found on a sphere (wrong directions, or not a femur).
    ParameterError
        Invalid direction vectors.
    """
    up, um = _frame(proximal, medial)
    v = femur.vertices
    n = vertex_normals(femur)
    seed = int(np.argmax(v @ (up + um)))
    start = np.linalg.norm(v - v[seed], axis=1) <= seed_radius
    everywhere = np.ones(len(v), dtype=bool)
    centre, radius, info = _grow_sphere(v, n, start, everywhere, tolerance=tolerance,
                                        max_normal_angle=max_normal_angle, max_iter=max_iter,
                                        min_vertices=min_vertices, what=f"femoral head of '{femur.name}'")
    info["seed"] = seed
    return centre, radius, info


# --------------------------------------------------------------------------------------------------
# knee: posterior condyles
# --------------------------------------------------------------------------------------------------

def knee_axis(femur: Mesh, proximal=(0.0, 0.0, 1.0), medial=(1.0, 0.0, 0.0),
              posterior=(0.0, 1.0, 0.0), *, distal_band: float = 0.04, patch_angle: float = 45.0,
              tolerance: float = 0.05, max_normal_angle: float = 30.0, max_iter: int = 50,
              min_vertices: int = 12):
    """Femoral flexion axis: the line through the centres of spheres fitted to the posterior condyles.

    Selection rule, in the anatomical frame given by ``proximal``, ``medial`` and ``posterior``
    (orthonormalised in that order):

    1. *Distal band*: vertices less than ``distal_band`` above the most distal vertex.
    2. *Sides*: the band is split at the middle of its medio-lateral extent into a medial and a
       lateral part (the intercondylar notch lies near the middle).
    3. *Condyle patches*: on each side, the vertices whose outward normal is within ``patch_angle``
       of the posterior-distal direction ``(posterior - proximal) / sqrt 2``: the articular
       surface that the tibia rolls on from extension to deep flexion.
    4. *Spheres*: a sphere is fitted to each patch, then refitted to the patch vertices within
       ``tolerance * radius`` of it whose normal is within ``max_normal_angle`` of the radial
       direction, until that set settles (as in :func:`femoral_head_centre`).

    Two spheres rather than one cylinder: the medial and lateral posterior condyles have different
    radii (the medial is larger), and one cylinder forced through both is pulled towards the better
    sampled condyle; the line through the two sphere centres is the usual "posterior condyle
    centres" approximation of the flexion axis, and needs no initial axis guess.

    Parameters
    ----------
    femur : Mesh
        The femur surface [m], with its distal end (the condyles).
    proximal, medial, posterior : array_like (3,)
        Anatomical directions in the mesh frame. Defaults are a right femur in a frame with +x
        towards the subject's left, +y posterior and +z superior (LHDL and BodyParts3D).
    distal_band : float
        Height [m] of the distal band (default 0.04 m, the height of adult posterior condyles).
    patch_angle : float
        Half-angle [deg] of the normal cone about the posterior-distal direction (default 45).
    tolerance, max_normal_angle, max_iter, min_vertices
        As in :func:`femoral_head_centre`.

    Returns
    -------
    point : (3,) ndarray
        Midpoint of the two sphere centres [m], a point on the axis.
    axis : (3,) ndarray
        Unit axis from the lateral to the medial condyle centre.
    info : dict
        ``medial`` and ``lateral``: dicts with ``centre``, ``radius`` and the fit information of
        each condyle (as in :func:`femoral_head_centre`); ``angle_to_medial_deg``: angle between
        the axis and the given medial direction; ``intercondylar_distance`` [m].

    Raises
    ------
    MeshError
        A condyle patch or fit has too few vertices.
    ParameterError
        Invalid direction vectors.
    """
    up, um, uq = _frame(proximal, medial, posterior)
    v = femur.vertices
    n = vertex_normals(femur)
    h = v @ up
    band = h <= h.min() + distal_band
    m = v @ um
    mid = 0.5 * (m[band].min() + m[band].max())
    pd = (uq - up) / np.sqrt(2.0)
    facing = n @ pd >= np.cos(np.radians(patch_angle))
    out = {}
    for side, on_side in (("medial", m >= mid), ("lateral", m < mid)):
        patch = band & on_side & facing
        c, r, fit = _grow_sphere(v, n, patch, patch, tolerance=tolerance,
                                 max_normal_angle=max_normal_angle, max_iter=max_iter,
                                 min_vertices=min_vertices,
                                 what=f"{side} posterior condyle of '{femur.name}'")
        out[side] = {"centre": c, "radius": r, **fit}
    d = out["medial"]["centre"] - out["lateral"]["centre"]
    length = float(np.linalg.norm(d))
    if length == 0:
        raise MeshError(f"knee axis of '{femur.name}': both condyle spheres have the same centre")
    axis = d / length
    point = 0.5 * (out["medial"]["centre"] + out["lateral"]["centre"])
    out["angle_to_medial_deg"] = float(np.degrees(np.arccos(np.clip(axis @ um, -1.0, 1.0))))
    out["intercondylar_distance"] = length
    return point, axis, out


# --------------------------------------------------------------------------------------------------
# proximal femur: trochanters
# --------------------------------------------------------------------------------------------------

def _shaft_axis(v, up):
    """Point and direction of the femoral shaft axis: the line fitted through the centroids of
    slabs at 30..60% of the bone's length below its proximal end."""
    h = v @ up
    top, length = h.max(), np.ptp(h)
    cs = []
    for frac in np.linspace(0.3, 0.6, 7):
        sl = np.abs(h - (top - frac * length)) < 0.025 * length
        if sl.sum() < 3:
            raise MeshError("femur landmarks: the shaft has no vertices at 30..60% of the length; "
                            "is this a whole femur?")
        cs.append(v[sl].mean(axis=0))
    cs = np.array(cs)
    centre = cs.mean(axis=0)
    _, _, vt = np.linalg.svd(cs - centre)
    d = vt[0] if vt[0] @ up > 0 else -vt[0]
    return centre, d


def femur_landmarks(femur: Mesh, proximal=(0.0, 0.0, 1.0), medial=(1.0, 0.0, 0.0),
                    posterior=(0.0, 1.0, 0.0), *, lesser_band=(0.045, 0.09), lesser_sector=(-15.0, 105.0)):
    """Femoral head centre, greater trochanter and lesser trochanter, found on the femur's shape.

    Rules (directions as in :func:`knee_axis`; lengths in metres):

    - *Femoral head centre*: :func:`femoral_head_centre`.
    - *Shaft axis*: the line through the centroids of slabs (5% of the length thick) at 30..60% of
      the bone's length below its proximal end.
    - *Greater trochanter* (its apex): the most proximal vertex lateral of the shaft axis by more
      than half the head radius (the head and neck are medial, so this is the trochanter's tip, where
      the piriformis inserts).
    - *Lesser trochanter*: the vertex farthest from the shaft axis among those ``lesser_band``
      (default 4.5..9 cm) below the head centre and within ``lesser_sector`` (default -15..105 deg)
      of the head's direction around the shaft axis, measured towards posterior: the posteromedial
      prominence below the neck, where psoas and iliacus insert.

    On the two femurs of ``../shared/data`` the lesser trochanter so found lies 4 mm from the
    BodyParts3D README's location and 4.7 mm from the LHDL psoas's insertion end.

    Returns
    -------
    dict
        ``femoral_head_centre``, ``greater_trochanter``, ``lesser_trochanter``: (3,) positions [m] in
        the mesh frame; ``head_radius`` [m]; ``shaft_point``, ``shaft_direction``; ``head_info``.
    """
    up, um, uq = _frame(proximal, medial, posterior)
    v = femur.vertices
    centre, radius, info = femoral_head_centre(femur, proximal=up, medial=um)
    p0, d = _shaft_axis(v, up)
    rel = v - p0
    along = rel @ d
    off = rel - along[:, None] * d  # offset from the shaft axis
    med = off @ um
    lateral = np.flatnonzero(med < -0.5 * radius)
    if len(lateral) == 0:
        raise MeshError(f"femur landmarks of '{femur.name}': no vertex lateral of the shaft axis")
    gt = lateral[np.argmax(v[lateral] @ up)]
    # the head's direction around the shaft axis, and each vertex's angle from it towards posterior
    hc = centre - p0
    hc -= (hc @ d) * d
    e1 = hc / np.linalg.norm(hc)
    e2 = np.cross(d, e1)
    if e2 @ uq < 0:
        e2 = -e2
    ang = np.degrees(np.arctan2(off @ e2, off @ e1))
    below = (centre @ up) - v @ up
    cand = np.flatnonzero((below >= lesser_band[0]) & (below <= lesser_band[1])
                          & (ang >= lesser_sector[0]) & (ang <= lesser_sector[1]))
    if len(cand) == 0:
        raise MeshError(f"femur landmarks of '{femur.name}': no vertex {lesser_band[0] * 1e3:.0f}.."
                        f"{lesser_band[1] * 1e3:.0f} mm below the head on its posteromedial side")
    lt = cand[np.argmax(np.linalg.norm(off[cand], axis=1))]
    return {"femoral_head_centre": np.asarray(centre, float), "head_radius": float(radius),
            "greater_trochanter": v[gt].copy(), "lesser_trochanter": v[lt].copy(),
            "shaft_point": p0, "shaft_direction": d, "head_info": info}


def acetabulum_centre(hip_bone: Mesh, head_centre, head_radius: float, *, shell: float = 0.006,
                      max_normal_angle: float = 45.0, tolerance: float = 0.08, min_vertices: int = 12):
    """Centre of the sphere fitted to the acetabulum (the hip socket) of a hip bone mesh.

    Rule: the hip bone's vertices within ``head_radius + shell`` of the femoral head centre whose
    outward normal points towards that centre (within ``max_normal_angle``; the socket is concave)
    form the initial patch; a sphere is fitted and refitted to the patch's vertices within
    ``tolerance * radius`` of it, as in :func:`femoral_head_centre` but with normals pointing
    inwards. The distance between this centre and the head's is a check on the hip joint centre
    (an anatomical hip has the two within a millimetre or two).

    Returns
    -------
    centre : (3,) ndarray [m]
    radius : float [m]
    info : dict
        ``n_vertices``, ``rms_residual`` [m], ``distance_to_head_centre`` [m].
    """
    hc = np.asarray(head_centre, float)
    v = hip_bone.vertices
    n = vertex_normals(hip_bone)
    d = v - hc
    dist = np.linalg.norm(d, axis=1)
    inward = -np.einsum("ij,ij->i", n, d) / np.maximum(dist, 1e-300)
    cos_max = np.cos(np.radians(max_normal_angle))
    patch = (dist <= head_radius + shell) & (inward >= cos_max)
    if patch.sum() < min_vertices:
        raise MeshError(f"acetabulum of '{hip_bone.name}': only {int(patch.sum())} vertices face the femoral "
                        f"head within {shell * 1e3:.0f} mm of it (need {min_vertices})")
    centre, radius, rms = fit_sphere(v[patch])
    for _ in range(20):
        dd = v - centre
        r_i = np.linalg.norm(dd, axis=1)
        inw = -np.einsum("ij,ij->i", n, dd) / np.maximum(r_i, 1e-300)
        new = patch & (np.abs(r_i - radius) <= tolerance * radius) & (inw >= cos_max)
        if new.sum() < min_vertices or np.array_equal(new, patch):
            break
        patch = new
        centre, radius, rms = fit_sphere(v[patch])
    return centre, radius, {"n_vertices": int(patch.sum()), "rms_residual": float(rms),
                            "distance_to_head_centre": float(np.linalg.norm(centre - hc))}


def hip_bone_landmarks(hip_bone: Mesh, proximal=(0.0, 0.0, 1.0), medial=(1.0, 0.0, 0.0),
                       posterior=(0.0, 1.0, 0.0), *, hip_centre=None) -> dict:
    """Landmarks of a hip bone (os coxae) from extreme points, in the frame of the directions given
    (defaults: a right hip bone with +x left, +y posterior, +z superior). Heights are fractions of
    the bone's superior-inferior extent ``h`` (0 = lowest vertex):

    - ``iliac_crest``: the highest vertex;
    - ``anterior_superior_iliac_spine``: the most anterior vertex with ``h > 0.6``;
    - ``anterior_inferior_iliac_spine`` (with ``hip_centre``, the femoral head centre [m]): the most
      anterior vertex 25..50 mm above the hip centre and lateral of it minus 1 cm (the spine just
      above the acetabular rim);
    - ``ischial_tuberosity``: the lowest vertex posterior of the bone's middle;
    - ``pubic_tubercle``: the most anterior vertex with ``h < 0.35``.
    """
    up, um, uq = _frame(proximal, medial, posterior)
    v = hip_bone.vertices
    z = v @ up
    h = (z - z.min()) / max(np.ptp(z), 1e-300)
    ant = -(v @ uq)
    post = v @ uq

    def pick(mask, score, what):
        idx = np.flatnonzero(mask)
        if len(idx) == 0:
            raise MeshError(f"hip bone landmarks of '{hip_bone.name}': no vertex for the {what}")
        return v[idx[np.argmax(score[idx])]].copy()

    out = {"iliac_crest": pick(h >= 0, h, "iliac crest"),
           "anterior_superior_iliac_spine": pick(h > 0.6, ant, "anterior superior iliac spine"),
           "ischial_tuberosity": pick(post > np.median(post), -h, "ischial tuberosity"),
           "pubic_tubercle": pick(h < 0.35, ant, "pubic tubercle")}
    if hip_centre is not None:
        hc = np.asarray(hip_centre, float)
        above = z - hc @ up
        out["anterior_inferior_iliac_spine"] = pick((above > 0.025) & (above < 0.05) & (v @ um < hc @ um + 0.01),
                                                    ant, "anterior inferior iliac spine")
    return out


def tibia_landmarks(tibia: Mesh, proximal=(0.0, 0.0, 1.0), medial=(1.0, 0.0, 0.0),
                    posterior=(0.0, 1.0, 0.0), **_) -> dict:
    """Landmarks of a tibia from extreme points (directions as in :func:`hip_bone_landmarks`):
    ``tibial_tuberosity``, the most anterior vertex 2..7 cm below the highest; ``medial_condyle``,
    the most medial vertex within 3 cm of the highest (the medial proximal tibia, beside the pes
    anserinus insertions of gracilis and sartorius)."""
    up, um, uq = _frame(proximal, medial, posterior)
    v = tibia.vertices
    below = (v @ up).max() - v @ up
    tub = np.flatnonzero((below > 0.02) & (below < 0.07))
    top = np.flatnonzero(below < 0.03)
    if len(tub) == 0 or len(top) == 0:
        raise MeshError(f"tibia landmarks of '{tibia.name}': the proximal tibia has too few vertices")
    return {"tibial_tuberosity": v[tub[np.argmax(-(v[tub] @ uq))]].copy(),
            "medial_condyle": v[top[np.argmax(v[top] @ um)]].copy()}


def fibula_landmarks(fibula: Mesh, proximal=(0.0, 0.0, 1.0), medial=(1.0, 0.0, 0.0),
                     posterior=(0.0, 1.0, 0.0), **_) -> dict:
    """``fibular_head``: the centroid of the fibula's vertices within 1.5 cm of its highest one."""
    up = _unit(proximal, "proximal")
    v = fibula.vertices
    h = v @ up
    return {"fibular_head": v[h >= h.max() - 0.015].mean(axis=0)}


def _femur_points(femur: Mesh, **_) -> dict:
    lm = femur_landmarks(femur)
    v = femur.vertices
    up, um, uq = _frame((0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0))
    gt, lt = lm["greater_trochanter"], lm["lesser_trochanter"]
    # intertrochanteric crest: the most posterior vertex between the two trochanters' heights,
    # lateral of the lesser trochanter (the quadrate tubercle lies on it, halfway up)
    h = v @ up
    band = (h > lt @ up) & (h < gt @ up) & (v @ um < lt @ um)
    crest = v[np.flatnonzero(band)[np.argmax(v[band] @ uq)]] if band.any() else 0.5 * (gt + lt)
    # linea aspera: the most posterior vertex of the shaft at 35..55% of the length below the top
    below = (h.max() - h) / max(np.ptp(h), 1e-300)
    mid = (below > 0.35) & (below < 0.55)
    aspera = v[np.flatnonzero(mid)[np.argmax(v[mid] @ uq)]]
    return {"femoral_head_centre": lm["femoral_head_centre"], "greater_trochanter": gt, "lesser_trochanter": lt,
            "intertrochanteric_crest": crest.copy(), "linea_aspera": aspera.copy()}


#: Landmark finders by bone kind (a body's ``anatomy`` in a scene): ``finder(mesh, hip_centre=...)``
#: with the mesh in the rest frame [m] -> {name: (3,) position}. Directions: right-side bones, +x
#: left, +y posterior, +z superior. ``femur``: femoral head centre, greater trochanter (apex),
#: lesser trochanter (:func:`femur_landmarks`), intertrochanteric crest (the most posterior vertex
#: between the trochanters' heights, lateral of the lesser) and linea aspera (the most posterior
#: vertex at 35..55% of the length below the top).
LANDMARK_FINDERS = {"femur": _femur_points, "hip_bone": hip_bone_landmarks, "tibia": tibia_landmarks,
                    "fibula": fibula_landmarks}


# --------------------------------------------------------------------------------------------------
# repair
# --------------------------------------------------------------------------------------------------

def _topology(faces):
    _, _, use = edge_topology(faces)
    boundary, non_manifold = int((use == 1).sum()), int((use > 2).sum())
    return boundary, non_manifold


def repair_mesh(mesh: Mesh, *, force: bool = False, joincomp: bool = False,
                remove_smallest_components: bool = True, snap_tolerance: float = 1e-6,
                reference=None):
    """Close the holes and remove the non-manifold parts of a mesh with MeshFix, and say what changed.

    The mesh is handed to :class:`pymeshfix.MeshFix` (``repair``: keep the largest component, remove
    degenerate and self-intersecting triangles, fill every hole), centred at its mean so that
    MeshFix's rounding is relative to the mesh size. Output vertices within ``snap_tolerance`` of an
    input vertex get that vertex's exact position back (MeshFix rounds coordinates slightly); the
    others are new (hole fill, re-triangulated intersections). The result is cleaned with
    :func:`~warpmuscle.preprocess.clean_mesh` and must be closed.

    Parameters
    ----------
    mesh : Mesh
        The mesh to repair [m], typically from ``load_mesh(..., require_closed=False)``.
    force : bool
        Also run MeshFix on a mesh that is already watertight (it then still removes
        self-intersections). By default a watertight mesh is returned unchanged, and the report says
        so.
    joincomp, remove_smallest_components : bool
        Passed to :meth:`pymeshfix.MeshFix.repair`.
    snap_tolerance : float
        Distance [m] under which an output vertex is taken to be an input vertex.
    reference : Mesh or (vertices, faces), optional
        Surface the distances are measured to; default the input mesh. Pass the intact surface when
        holes were cut on purpose, to measure how far the filled holes are from it.

    Returns
    -------
    repaired : Mesh
        The closed mesh, named as the input.
    report : dict
        ``action`` (what was done, in words); ``changed``; ``vertices_before``/``_after``,
        ``faces_before``/``_after``, ``boundary_edges_before``/``_after``,
        ``non_manifold_edges_before``/``_after``, ``watertight_before``/``_after``,
        ``volume_before``/``_after`` [m^3]; ``vertices_kept`` (input vertices still there, at their
        exact place), ``vertices_removed``, ``vertices_added`` (new positions),
        ``max_snap`` [m] (largest rounding undone by snapping); ``max_distance`` [m]: the largest
        distance from a repaired vertex to the reference surface (0 when nothing moved; for a filled
        hole measured against the holed input it is about the hole's radius);
        ``max_reference_distance`` [m]: the largest distance from a reference vertex to the
        repaired surface (how much was cut away); ``summary``: one line.

    Raises
    ------
    MeshError
        MeshFix could not produce a closed manifold surface.
    """
    import pymeshfix

    v0, f0 = mesh.vertices, mesh.faces
    b0, nm0 = _topology(f0)
    rep = {"vertices_before": len(v0), "faces_before": len(f0), "boundary_edges_before": b0,
           "non_manifold_edges_before": nm0, "watertight_before": b0 == 0 and nm0 == 0,
           "volume_before": mesh.volume()}
    if rep["watertight_before"] and not force:
        rep.update(action="none: the mesh is already watertight", changed=False,
                   vertices_after=len(v0), faces_after=len(f0), boundary_edges_after=0,
                   non_manifold_edges_after=0, watertight_after=True, volume_after=rep["volume_before"],
                   vertices_kept=len(v0), vertices_removed=0, vertices_added=0, max_snap=0.0,
                   max_distance=0.0, max_reference_distance=0.0)
        rep["summary"] = f"'{mesh.name}': already watertight, not repaired"
        return mesh, rep

    shift = v0.mean(axis=0)
    fix = pymeshfix.MeshFix(np.ascontiguousarray(v0 - shift), np.ascontiguousarray(f0, dtype=np.int32))
    fix.repair(joincomp=joincomp, remove_smallest_components=remove_smallest_components)
    v1 = np.asarray(fix.points, dtype=np.float64) + shift
    f1 = np.asarray(fix.faces, dtype=np.int64)
    if len(f1) == 0:
        raise MeshError(f"'{mesh.name}': MeshFix removed every triangle; the mesh cannot be repaired")
    dist, near = cKDTree(v0).query(v1)
    snap = dist <= snap_tolerance
    v1[snap] = v0[near[snap]]
    kept = np.unique(near[snap])
    try:
        fixed = clean_mesh(v1, f1, units="m", keep_largest=False, require_closed=True,
                           name=mesh.name, source=f"{mesh.report.source} (repaired with MeshFix)")
    except MeshError as exc:
        raise MeshError(f"'{mesh.name}': MeshFix did not produce a closed surface: {exc}") from exc

    if reference is None:
        rv, rf = v0, f0
    elif isinstance(reference, Mesh):
        rv, rf = reference.vertices, reference.faces
    else:
        rv, rf = (np.asarray(a) for a in reference)
    d_out = surface_distance(fixed.vertices, rv, rf)
    d_in = surface_distance(rv, fixed.vertices, fixed.faces)
    rep.update(vertices_after=len(fixed.vertices), faces_after=len(fixed.faces), boundary_edges_after=0,
               non_manifold_edges_after=0, watertight_after=True, volume_after=fixed.volume(),
               vertices_kept=len(kept), vertices_removed=len(v0) - len(kept),
               vertices_added=int((~snap).sum()),
               max_snap=float(dist[snap].max()) if snap.any() else 0.0,
               max_distance=float(d_out.max()), max_reference_distance=float(d_in.max()))
    if rep["vertices_added"] == 0 and rep["vertices_removed"] == 0:
        ids = cKDTree(v0).query(fixed.vertices)[1]
        same = (len(fixed.faces) == len(f0)
                and np.array_equal(np.unique(np.sort(ids[fixed.faces], axis=1), axis=0),
                                   np.unique(np.sort(f0, axis=1), axis=0)))
        rep["changed"] = not same
    else:
        rep["changed"] = True
    what = []
    if b0:
        what.append(f"closed {b0} boundary edges")
    if nm0:
        what.append(f"removed {nm0} non-manifold edges")
    what.append(f"{rep['vertices_removed']} vertices removed, {rep['vertices_added']} added, "
                f"{rep['faces_before']} -> {rep['faces_after']} faces")
    rep["action"] = "MeshFix repair: " + "; ".join(what)
    ref = "input" if reference is None else "reference"
    rep["summary"] = (f"'{mesh.name}': {rep['action']}; largest distance from a repaired vertex to the "
                      f"{ref} surface {rep['max_distance'] * 1e3:.3g} mm, from an {ref} vertex to the "
                      f"repaired surface {rep['max_reference_distance'] * 1e3:.3g} mm")
    return fixed, rep
