"""Figures. Every function returns a matplotlib Figure and never calls ``show()``."""

from __future__ import annotations

import numpy as np

__all__ = ["plot_preprocessed"]


def _figure(**kw):
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    return Figure(**kw)


def _equal_3d(ax, pts):
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    c, r = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)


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
