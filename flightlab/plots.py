"""PNG plots (matplotlib, headless Agg backend): the learned barrier over a pair's relative position.

matplotlib is the field's standard for publication-style figures; writing PNGs by hand would be
code of our own with none of its axes, colour maps or contours.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_barriers(
    panels: list[tuple[str, object, np.ndarray, np.ndarray]],
    path: str | Path,
    extent_m: float,
    circles: list[tuple[float, str]] | None = None,
) -> Path:
    """One panel per ``(title, model, expert z, layer z)``: h over z = p~_j - p~_i, with the
    zero level set and the expert features. ``circles``: reference radii (m) with labels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(panels)
    fig, axes = plt.subplots(1, n, figsize=(5.2 * n, 4.6), squeeze=False)
    g = np.linspace(-extent_m, extent_m, 161)
    xx, yy = np.meshgrid(g, g)
    grid = np.stack([xx.ravel(), yy.ravel()], axis=1)
    for ax, (title, model, z_exp, z_layer) in zip(axes[0], panels):
        h = model(grid)[0].reshape(xx.shape)
        lim = max(float(np.percentile(np.abs(h), 50)), 1e-6)  # clip the deep interior
        im = ax.contourf(
            xx, yy, np.clip(h, -lim, lim), levels=np.linspace(-lim, lim, 25), cmap="RdBu"
        )
        if len(z_layer):
            ax.scatter(z_layer[:, 0], z_layer[:, 1], s=0.5, c="tab:red", alpha=0.05, label="X_L")
        if len(z_exp):
            # h is symmetric, h(z) = h(-z): show the expert features of both orders of the pair.
            both = np.concatenate([z_exp, -z_exp])
            ax.scatter(both[:, 0], both[:, 1], s=0.5, c="0.3", alpha=0.15, label="expert")
        ax.contour(xx, yy, h, levels=[0.0], colors="lime", linewidths=2.0)
        for r, label in circles or []:
            t = np.linspace(0, 2 * np.pi, 200)
            ax.plot(r * np.cos(t), r * np.sin(t), "--", color="tab:green", lw=1)
            ax.annotate(label, (r * 0.71, r * 0.71), color="tab:green", fontsize=8)
        ax.set_title(title)
        ax.set_xlabel("p_x,r (m)")
        ax.set_ylabel("p_y,r (m)")
        ax.set_aspect("equal")
        fig.colorbar(im, ax=ax, label="h")
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp.png")
    fig.savefig(tmp, dpi=80)
    plt.close(fig)
    tmp.replace(out)
    return out
