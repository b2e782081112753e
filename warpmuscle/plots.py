"""Figures. Every function returns a matplotlib Figure and never calls ``show()``."""

from __future__ import annotations

import numpy as np

__all__ = ["save_figure", "plot_frame_3d", "plot_preprocessed", "plot_scene", "plot_metrics_heatmap", "plot_muscle_sweep", "plot_speed_accuracy"]


def _figure(**kw):
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    return Figure(**kw)


def save_figure(fig, path, **kw) -> str:
    """``fig.savefig(path)``, a failed write (disk full, read-only folder) as one clear error."""
    from .errors import OutputError
    from .paths import describe_write_error

    try:
        fig.savefig(path, **kw)
    except OSError as exc:
        import contextlib
        import os

        with contextlib.suppress(OSError):
            os.unlink(path)  # no half-written figure left behind
        raise OutputError(describe_write_error(path, exc)) from None
    return str(path)


def _equal_3d(ax, pts):
    """Equal scale on all axes, the box fitted to the data (no wasted cube)."""
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    ext = np.maximum(hi - lo, 1e-9 + 0.05 * (hi - lo).max())
    c = (lo + hi) / 2
    ax.set_xlim(c[0] - ext[0] / 2, c[0] + ext[0] / 2)
    ax.set_ylim(c[1] - ext[1] / 2, c[1] + ext[1] / 2)
    ax.set_zlim(c[2] - ext[2] / 2, c[2] + ext[2] / 2)
    ax.set_box_aspect(ext)


def plot_preprocessed(res, *, show_mesh: bool = True):
    """Three panels like thesis Figures 7, 10/12 and 16: the harmonic field on the surface, the
    contours with their template correspondences, and the fibres' mass-spring network."""
    from matplotlib import cm
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

    fig = _figure(figsize=(15, 5.5), layout="constrained")
    v, f = res.mesh.vertices * 100, res.mesh.faces  # cm for display
    u = res.field.values
    titles = ["Harmonic field (origin dark, insertion light)", "Contours and matched corners",
              "Fibres and mass-spring network"]
    for p in range(3):
        ax = fig.add_subplot(1, 3, p + 1, projection="3d")
        ax.set_title(titles[p], fontsize=10)
        if p == 0:
            uf = u[f].mean(axis=1)
            uf = (uf - uf.min()) / max(np.ptp(uf), 1e-300)
            ax.add_collection3d(Poly3DCollection(v[f], facecolors=cm.gray(0.1 + 0.85 * uf), linewidths=0))
            ax.scatter(*v[res.origin].T, s=2, c="tab:red", label="origin")
            ax.scatter(*v[res.insertion].T, s=2, c="tab:blue", label="insertion")
            ax.legend(loc="upper left", fontsize=8)
        elif show_mesh:
            ax.add_collection3d(Poly3DCollection(v[f], facecolors=(0.8, 0.5, 0.5, 0.06), linewidths=0))
        if p == 1:
            colours = cm.viridis(np.linspace(0, 1, res.n_slices))
            for k in range(res.n_slices):
                c = res.contour(k) * 100
                cc = np.vstack([c, c[:1]])
                ax.plot(*cc.T, color=colours[k], lw=1)
                ax.scatter(*c[res.contour_corners[k]].T, color="k", s=6)
                ax.scatter(*c[res.contour_corners[k][:1]].T, color="tab:red", s=12)
        if p == 2:
            nodes = res.network.nodes * 100
            sp_ = res.network.springs
            seg = np.stack([nodes[sp_[:, 0]], nodes[sp_[:, 1]]], axis=1)
            ax.add_collection(Line3DCollection(seg, colors="k", linewidths=0.3, alpha=0.5))
            ax.scatter(*nodes.T, s=2, c="m")
            bad = res.outside.reshape(-1)
            if bad.any():
                ax.scatter(*nodes[bad].T, s=10, c="r", label=f"{bad.sum()} outside contour")
                ax.legend(loc="upper left", fontsize=8)
        _equal_3d(ax, v)
        ax.set_xlabel("x (cm)")
        ax.set_ylabel("y (cm)")
        ax.set_zlabel("z (cm)")
    fig.suptitle(f"{res.name}: {res.mesh.vertex_count} vertices, {res.n_slices} slices, {res.n_fibres} fibres")
    return fig


_MUSCLE_COLOURS = ["tab:red", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan",
                   "darkred", "gold", "navy", "lime"]


def plot_scene(scene, preprocessed: dict | None = None, *, max_bone_faces: int = 6000, q: dict | None = None):
    """Bones, muscles and attachment areas of a scene in two views (anterior and lateral); with
    ``preprocessed`` ({muscle: MuscleFibres}) also the contours and fibres (thesis Figures 10, 12, 16)."""
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

    from .scene import attachment_ids

    fig = _figure(figsize=(12, 9), layout="constrained")
    poses = scene.skeleton.poses(q)
    allpts = []
    views = [(0, -90, "seen along +y"), (0, 0, "seen along -x")]
    bones = {}
    for body, bs in scene.bodies.items():
        if bs.mesh is None:
            continue
        m = scene.bone_mesh(body)
        v, f = m.vertices, m.faces
        if len(f) > max_bone_faces:  # decimate for display (quadric edge collapse, fast-simplification)
            import trimesh

            d = trimesh.Trimesh(v, f, process=False).simplify_quadric_decimation(face_count=max_bone_faces)
            v, f = np.asarray(d.vertices), np.asarray(d.faces)
        v = poses[body].apply(v)[0] * 100
        bones[body] = (v, f)
        allpts.append(v)
    muscles = {}
    for k, name in enumerate(scene.muscles):
        mm = scene.muscle_mesh(name)
        o, i = attachment_ids(scene, name)
        muscles[name] = (mm.vertices * 100, mm.faces, o, i, _MUSCLE_COLOURS[k % len(_MUSCLE_COLOURS)])
        allpts.append(mm.vertices * 100)
    allpts = np.concatenate(allpts)
    for p, (elev, azim, title) in enumerate(views):
        ax = fig.add_subplot(1, 2, p + 1, projection="3d")
        for body, (v, f) in bones.items():
            ax.add_collection3d(Poly3DCollection(v[f], facecolors=(0.75, 0.72, 0.65, 0.35), linewidths=0))
        for name, (v, f, o, i, col) in muscles.items():
            show = preprocessed is None or name not in preprocessed
            ax.add_collection3d(Poly3DCollection(v[f], facecolors=col, alpha=0.35 if show else 0.08, linewidths=0))
            ax.scatter(*v[o].T, s=3, c="k")
            ax.scatter(*v[i].T, s=3, c="tab:blue")
            if preprocessed and name in preprocessed:
                res = preprocessed[name]
                for kk in range(res.n_slices):
                    c = res.contour(kk) * 100
                    ax.plot(*np.vstack([c, c[:1]]).T, color=col, lw=0.6)
                nodes = res.network.nodes * 100
                seg = np.stack([nodes[res.network.springs[:, 0]], nodes[res.network.springs[:, 1]]], axis=1)
                ax.add_collection(Line3DCollection(seg, colors="k", linewidths=0.2, alpha=0.4))
        _equal_3d(ax, allpts)
        from matplotlib.ticker import MaxNLocator

        for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
            axis.set_major_locator(MaxNLocator(4))
        ax.view_init(elev=elev, azim=azim)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("x (cm)")
        ax.set_ylabel("y (cm)")
        ax.set_zlabel("z (cm)")
    handles = [__import__("matplotlib.patches", fromlist=["Patch"]).Patch(color=c, label=n)
               for n, (_, _, _, _, c) in muscles.items()]
    fig.legend(handles=handles, loc="lower center", ncol=min(6, len(handles)), fontsize=8)
    fig.suptitle(f"scene '{scene.name}': {len(bones)} bones, {len(muscles)} muscles "
                 "(black: origin areas, blue: insertion areas)")
    return fig


def plot_metrics_heatmap(rows, method: str = "fd_poly"):
    """RMS error [cm] per (muscle, sweep) x line as a heatmap (thesis Figures 18 and 20)."""
    sel = [r for r in rows if r["method"] == method]
    keys = sorted({(r["muscle"], r["sweep"]) for r in sel})
    lines = list(dict.fromkeys(r["line"] for r in sel))
    M = np.full((len(keys), len(lines)), np.nan)
    for r in sel:
        M[keys.index((r["muscle"], r["sweep"])), lines.index(r["line"])] = r["rms_cm"]
    fig = _figure(figsize=(1.2 + 0.55 * len(lines), 1.5 + 0.4 * len(keys)), layout="constrained")
    ax = fig.add_subplot(1, 1, 1)
    from matplotlib.colors import LogNorm

    finite = M[np.isfinite(M) & (M > 0)]
    norm = LogNorm(vmin=max(finite.min(), 1e-2), vmax=finite.max()) if finite.size else None
    im = ax.imshow(M, aspect="auto", cmap="viridis", norm=norm)
    ax.set_xticks(range(len(lines)), lines, rotation=60, ha="right", fontsize=8)
    ax.set_yticks(range(len(keys)), [f"{m} / {j}" for m, j in keys], fontsize=8)
    for i in range(len(keys)):
        for j in range(len(lines)):
            if np.isfinite(M[i, j]):
                ax.text(j, i, f"{M[i, j]:.1f}", ha="center", va="center", fontsize=6,
                        color="w" if norm is not None and M[i, j] < np.sqrt(norm.vmin * norm.vmax) else "k")
    fig.colorbar(im, ax=ax, label="RMS error vs fibres (cm)")
    ax.set_title(f"Moment-arm RMS error against the fibres' tendon-excursion moment arm ({method})", fontsize=10)
    return fig


def plot_muscle_sweep(data: dict, muscle: str, sweep: str):
    """Thesis Appendix A style: the fibres' moment arms with the common lines (thesis method and
    fixed topology), the via-point count per threshold, and the adaptive moment arms per threshold,
    the thesis's adaptive line beside the improved one (smoothed thesis method).
    ``data``: :func:`warpmuscle.h5.run.read_muscle_sweep` (angles [rad], moment arms [m])."""
    from . import lines as L

    ang = np.rad2deg(data["angle"])
    label = sweep.replace("_", " ").capitalize()
    fig = _figure(figsize=(19, 9), layout="constrained")
    axs = fig.subplots(2, 3)
    fibres = data["fibres"]
    common = [t for t in L.LINE_TYPES if t != "fibres"]
    lines = data["lines"]

    def family(thesis):
        names = [n for n in lines if (a := L.adaptive_threshold(n)) and a[1] == thesis]
        return sorted(names, key=lambda n: L.adaptive_threshold(n)[0])

    improved, thesis = family(False), family(True)
    viridis = __import__("matplotlib").colormaps["viridis"]
    for ax, title, names, ds in [
        (axs[0, 0], "Common and built lines (thesis method, smoothed)", common, "moment_arm_smoothed"),
        (axs[0, 1], "Common and built lines (fixed topology)", common, "moment_arm_fixed_topology"),
        (axs[1, 0], "Improved adaptive line per threshold (smoothed)", improved, "moment_arm_smoothed"),
        (axs[1, 1], "Thesis's adaptive line per threshold (smoothed)", thesis, "moment_arm_smoothed"),
    ]:
        f = fibres[ds] * 100
        with np.errstate(invalid="ignore"), __import__("warnings").catch_warnings():
            __import__("warnings").simplefilter("ignore", RuntimeWarning)  # all-NaN frames: nothing drawn
            ax.fill_between(ang, np.nanmin(f, axis=1), np.nanmax(f, axis=1), color="0.85", label="fibres (range)")
            ax.plot(ang, np.nanmean(f, axis=1), "k--", lw=1.5, label="fibres (mean)")
        adaptive = names is improved or names is thesis
        cmap = viridis if adaptive else __import__("matplotlib").colormaps["tab10"]
        for k, n in enumerate(names):
            if n in lines:
                col = cmap(k / max(len(names) - 1, 1)) if adaptive else cmap(k)
                ax.plot(ang, lines[n][ds] * 100, color=col, lw=1, label=n)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(f"{label} (deg)")
        ax.set_ylabel("Moment arm (cm)")
        ax.legend(fontsize=6, ncol=2)
    # the thesis's line can run off by metres: the improved panel keeps the fibres' scale
    f = fibres["moment_arm_smoothed"] * 100
    if np.isfinite(f).any():  # (a diverged world's fibres are NaN: its panels stay empty)
        span = max(float(np.nanmax(f) - np.nanmin(f)), 1.0)
        axs[1, 0].set_ylim(float(np.nanmin(f)) - span, float(np.nanmax(f)) + span)
    for ax, names, title in [(axs[0, 2], improved, "Via points of the improved adaptive line"),
                             (axs[1, 2], thesis, "Via points of the thesis's adaptive line")]:
        for k, n in enumerate(names):
            ax.plot(ang, lines[n]["via_point_count"], color=viridis(k / max(len(names) - 1, 1)), label=n)
        ax.set_yscale("symlog")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(f"{label} (deg)")
        ax.set_ylabel("Via points")
        if names:
            ax.legend(fontsize=6, ncol=2)
    fig.suptitle(f"{muscle}, {label}: moment arms (OpenSim sign r = -dL/dq)")
    return fig


def pareto_front(times, errors) -> list[int]:
    """Indices of the points no other point beats in both time and error (sorted by time)."""
    idx = [i for i in np.argsort(times, kind="stable") if np.isfinite(errors[i]) and np.isfinite(times[i])]
    front, best = [], np.inf
    for i in idx:
        if errors[i] < best:
            front.append(int(i))
            best = errors[i]
    return front


def _fmt_value(v):
    import json

    if isinstance(v, tuple):
        v = list(v)
    return json.dumps(v) if not isinstance(v, str) else v


def plot_speed_accuracy(rows, err: dict, ref, varied, *, reference: str = "finest", line: str = "fibres",
                        method: str = "fd_poly"):
    """Wall time per cell against its moment-arm error, the Pareto front marked, and the cells'
    varied parameters beside it (``warpmuscle.report.speed_accuracy`` computes the inputs).

    ``rows``: the sweep file's /cells rows; ``err``: {cell id: error [cm]}; ``ref``: the reference
    cell's id (or None); ``varied``: the parameter keys the cells vary.
    """
    pts = [r for r in rows if r["id"] in err]
    fig = _figure(figsize=(10.0, 5.2), layout="constrained")
    ax, side = fig.subplots(1, 2, width_ratios=[3, 2])
    side.axis("off")
    t = np.array([r["wall_time_s"] for r in pts], float)
    e = np.array([err[r["id"]] for r in pts], float)
    ax.scatter(t, e, s=28, color="tab:blue", zorder=3, label="cell (number = cell #)")
    front = pareto_front(t, e) if len(pts) else []
    if front:
        ax.step(t[front], e[front], where="post", color="tab:red", lw=1.2, zorder=2)
        ax.scatter(t[front], e[front], s=80, facecolors="none", edgecolors="tab:red", lw=1.5, zorder=4,
                   label="Pareto front")
    if ref is not None and ref in [r["id"] for r in pts]:
        k = [r["id"] for r in pts].index(ref)
        ax.scatter([t[k]], [e[k]], marker="*", s=160, color="gold", edgecolors="k", zorder=5, label="reference")
    # cells on the same spot (e.g. differing only in thresholds) share one label: "1,2"
    spots = []  # groups of points at the same error and within 3 % of the time axis
    span = float(np.nanmax(t) - np.nanmin(t)) if len(t) else 0.0
    for k in range(len(pts)):
        for g in spots:
            if e[g[0]] == e[k] and abs(t[g[0]] - t[k]) <= 0.03 * span + 1e-12:
                g.append(k)
                break
        else:
            spots.append([k])
    for ks in spots:
        ax.annotate(",".join(str(pts[k]["index"] + 1) for k in ks), (t[ks[0]], e[ks[0]]), textcoords="offset points",
                    xytext=(4, 4), fontsize=7)
    if len(t) and np.nanmin(t) > 0 and np.nanmax(t) / np.nanmin(t) > 10:
        ax.set_xscale("log")
    ax.set_xlabel("wall time per cell [s]")
    what = "fibres' mean moment arm" if line == "fibres" else f"{line} moment arm"
    ax.set_ylabel(f"RMS error of the {what} [cm]" if reference != "fibres" else f"RMS of {line} vs fibres [cm]")
    failed = sum(r["status"] in ("failed", "diverged") for r in rows)
    pend = sum(r["status"] == "pending" for r in rows)
    ref_txt = "the fibres" if reference == "fibres" else f"cell {ref}"
    ax.set_title(f"speed vs accuracy ({method}; reference {ref_txt})"
                 + (f"; {failed} failed/diverged" if failed else "") + (f"; {pend} pending" if pend else ""),
                 fontsize=9)
    ax.grid(True, alpha=0.3)
    if pts:
        ax.legend(fontsize=8)
    # the Pareto cells' parameters (what is worth running), then the rest up to what fits
    lines = ["Pareto front (fastest first):"]
    order = list(front) + [k for k in range(len(pts)) if k not in front]
    for n, k in enumerate(order):
        if n == len(front):
            lines.append("other cells:")
        r = pts[k]
        desc = ", ".join(f"{key.split('.')[-1]}={_fmt_value(r['params'].get(key))}" for key in varied) or r["id"]
        text = f"#{r['index'] + 1}{' (ref)' if r['id'] == ref else ''}: {desc}"
        lines.append(text if len(text) <= 64 else text[:61] + "...")
        if len(lines) >= 30 and n + 1 < len(order):
            lines.append(f"... ({len(order) - n - 1} more in cells.csv)")
            break
    txt = side.text(0.0, 1.0, "\n".join(lines), va="top", ha="left", fontsize=6.5, family="monospace",
                    transform=side.transAxes, clip_on=False)
    txt.set_in_layout(False)
    return fig


def plot_frame_3d(geo: dict, frame: int, muscle: str, sweep: str, *, max_fibres: int = 400):
    """One frame of a muscle in 3D with its bones and fibres, seen from two sides: the posed bones
    (grey, cut to the muscle's neighbourhood), the muscle surface (translucent red) and every fibre
    as a polyline (dark), in cm.
    ``geo``: :func:`warpmuscle.h5.run.read_geometry`."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    n = len(geo["angle"])
    k = frame if frame >= 0 else n + frame
    fig = _figure(figsize=(12, 6.5), layout="constrained")
    surf = geo["surface_vertices"][k] * 100
    fibres = np.transpose(geo["fibre_nodes"][k], (1, 0, 2)) * 100  # (fibre, slice, 3)
    lo, hi = surf.min(axis=0), surf.max(axis=0)
    pad = 0.5 * (hi - lo).max()
    box_lo, box_hi = lo - pad, hi + pad  # bones are cut to the muscle's neighbourhood
    bones = {}
    for body, b in geo["bones"].items():
        v = (np.einsum("ij,nj->ni", b["rotation"][k], b["vertices"]) + b["translation"][k]) * 100
        inside = ((v >= box_lo) & (v <= box_hi)).all(axis=1)
        f = b["faces"][inside[b["faces"]].all(axis=1)]
        if len(f):
            bones[body] = (v, f)
    pts = np.concatenate([surf] + [v[np.unique(f)] for v, f in bones.values()])
    for p, (elev, azim, title) in enumerate([(10, -90, "front"), (10, 0, "side")]):
        ax = fig.add_subplot(1, 2, p + 1, projection="3d")
        for body, (v, f) in bones.items():
            ax.add_collection3d(Poly3DCollection(v[f], facecolors=(0.75, 0.72, 0.65, 0.45), linewidths=0,
                                                 label=body))
        if "surface_faces" in geo:
            ax.add_collection3d(Poly3DCollection(surf[geo["surface_faces"]], facecolors=(0.85, 0.25, 0.25, 0.12),
                                                 linewidths=0))
        for line in fibres[:max_fibres]:
            ax.plot(*line.T, color="0.1", lw=0.5)
        _equal_3d(ax, pts)
        ax.view_init(elev=elev, azim=azim)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("x (cm)")
        ax.set_ylabel("y (cm)")
        ax.set_zlabel("z (cm)")
    fig.suptitle(f"{muscle}, {sweep.replace('_', ' ')} at {np.rad2deg(geo['angle'][k]):.1f} deg (frame {k} of {n}): "
                 f"{len(fibres)} fibres, bones {', '.join(bones) or 'none'}")
    return fig
