"""Pictures, written atomically: particle snapshots and the pattern library (paper Fig. 2)."""
from __future__ import annotations

import os

import numpy as np

from jaxbreak.breakage.library import PatternLibrary
from jaxbreak.core.files import atomic_path
from jaxbreak.core.validation import finite_number as _finite

__all__ = ["snapshot_png", "plot_library"]


def snapshot_png(path: str, position, mass, alive, *, radius=None, title: str = "", mass_max=None,
                 view=(0, 2)) -> None:
    """A 2-D scatter snapshot coloured by particle mass (blue = light, red = heavy)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pos = np.asarray(position)[np.asarray(alive)]
    m = np.asarray(mass)[np.asarray(alive)]
    fig, ax = plt.subplots(figsize=(6, 6), dpi=100)
    size = 4.0 if radius is None else (np.asarray(radius)[np.asarray(alive)] * 2000) ** 2 / 10
    sc = ax.scatter(pos[:, view[0]], pos[:, view[1]], c=m * 1000, s=size, cmap="jet", vmin=0,
                    vmax=(mass_max or (m.max() if len(m) else 1)) * 1000)
    fig.colorbar(sc, ax=ax, label="particle mass [g]")
    ax.set_aspect("equal")
    ax.set_xlabel("xyz"[view[0]] + " [m]")
    ax.set_ylabel("xyz"[view[1]] + " [m]")
    ax.set_title(title)
    with atomic_path(path, ".png") as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def plot_library(library: PatternLibrary, path, *, shape=0, explode: float | None = None,
                 dpi: int = 110, panel_size: float = 3.2) -> str:
    """PNG like the paper's Fig. 2: a shape and its pattern for every finer class.

    One 3-D panel for the shape (default the initial particle) and one per pattern, each
    fragment in its own colour, drawn at its pose plus ``explode`` [m] more along the
    centroid direction (default 10 % of the shape radius, as Fig. 2's +2 mm on 40 mm;
    display only, the library is not changed).  Written atomically.  Returns the path.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    k = library.shape_index(shape)
    root = library.shapes[k]
    extra = 0.1 * root.template.radius if explode is None else _finite(explode, "explode")
    pats = [p for p in library.patterns if p.parent == k]
    if not pats:
        raise ValueError(f"shape {root.name!r} has no patterns to plot")
    fig = plt.figure(figsize=(panel_size * (1 + len(pats)), panel_size + 0.4))
    cmap = plt.get_cmap("tab20")
    light = np.array([0.4, -0.5, 0.77])
    light /= np.linalg.norm(light)
    elev, azim = np.radians(20.0), np.radians(-60.0)
    eye = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    lim = 1.02 * (root.template.radius + max(extra, 0.0) + abs(library.explosion_offset) * library.levels)

    def draw(ax, solids, title):
        polys, colours = [], []
        for n, (verts, faces) in enumerate(solids):
            tri = verts[faces]
            normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
            front = normal @ eye > 0.0  # convex solids: back faces are hidden anyway
            shade = 0.45 + 0.55 * np.clip(normal[front] @ light, 0.0, 1.0)
            base = np.array(cmap(n % 20)[:3])
            polys.extend(tri[front])
            colours.extend(np.clip(base[None] * shade[:, None], 0, 1))
        # edges in the face colour hide the anti-aliasing seams between triangles
        ax.add_collection3d(Poly3DCollection(polys, facecolors=colours, edgecolors=colours, linewidths=0.3))
        ax.set_xlim(-lim, lim), ax.set_ylim(-lim, lim), ax.set_zlim(-lim, lim)
        ax.set_box_aspect((1, 1, 1), zoom=1.3)
        ax.view_init(elev=20.0, azim=-60.0)
        ax.set_axis_off()
        ax.set_title(title, fontsize=9)

    ax = fig.add_subplot(1, 1 + len(pats), 1, projection="3d")
    mass_g = 1e3 * library.density * root.template.volume
    draw(ax, [(root.template.vertices, root.template.faces)], f"{root.name}\n{root.size_class} mm, {mass_g:.1f} g")
    for n, p in enumerate(pats):
        solids = []
        for f, t, r in zip(p.fragments, p.translations, p.rotations):
            tmpl = library.shapes[int(f)].template
            dist = np.linalg.norm(t)
            shift = extra * t / dist if dist > 0 else np.zeros(3)
            solids.append((t + shift + tmpl.vertices @ r.T, tmpl.faces))
        ax = fig.add_subplot(1, 1 + len(pats), 2 + n, projection="3d")
        draw(ax, solids, f"{library.size_classes[p.class_index]} mm\n{p.n_fragments} fragments ({p.kind})")
    fig.subplots_adjust(left=0.0, right=1.0, bottom=0.0, top=0.86, wspace=0.0)
    try:
        with atomic_path(path, ".png") as tmp:
            fig.savefig(tmp, format="png", dpi=dpi)
    finally:
        plt.close(fig)
    return os.fspath(path)
