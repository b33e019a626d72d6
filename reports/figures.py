"""Figures of the success-rate matrix (matplotlib, headless): the heatmap that the MLflow runs
carry as `matrix/heatmap.png` and the report shows."""
from __future__ import annotations

import pandas as pd


def heatmap(matrix: pd.DataFrame, title: str = "success rate per setting and round"):
    """A matplotlib Figure: settings down, rounds across (grids have many settings, runs few
    rounds), each cell annotated with its success rate."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = matrix.T
    n_s, n_r = m.shape
    fig, ax = plt.subplots(figsize=(max(4.5, 0.8 * n_r + 3.5), max(2.5, 0.32 * n_s + 1.2)))
    im = ax.imshow(m.to_numpy(dtype=float), vmin=0, vmax=1, cmap="viridis", aspect="auto")
    ax.set_yticks(range(n_s), m.index, fontsize=8)
    ax.set_xticks(range(n_r), [f"round {r}" for r in m.columns], fontsize=8)
    for i in range(n_s):
        for j in range(n_r):
            v = m.iat[i, j]
            if pd.notna(v):
                ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=7,
                        color="black" if v > 0.6 else "white")
    fig.colorbar(im, ax=ax, label="success rate", fraction=0.05)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def family_tree(tree: list[dict], sr_now: dict[str, float], title: str = "grid family tree"):
    """A matplotlib Figure of the frontier's admissions (`frontier/tree.json` entries: name, parent,
    knob, before, after, direction, round): grid settings at the left, each admitted setting one
    column right of its parent, joined by its edit; every node coloured by its SR now (grey: never
    measured) and labelled with it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kids: dict[str, list[dict]] = {}
    for a in tree:
        kids.setdefault(a["parent"], []).append(a)
    admitted = {a["name"] for a in tree}
    roots = [p for p in dict.fromkeys(a["parent"] for a in tree) if p not in admitted]
    pos: dict[str, tuple[int, float]] = {}
    row = [0.0]

    def place(name: str, depth: int) -> float:
        children = kids.get(name, [])
        if not children:
            y = row[0]
            row[0] += 1
        else:
            y = sum(place(c["name"], depth + 1) for c in children) / len(children)
        pos[name] = (depth, y)
        return y

    for r in roots:
        place(r, 0)
        row[0] += 0.4  # a gap between families
    depth = max((d for d, _ in pos.values()), default=0)
    fig, ax = plt.subplots(figsize=(3.0 + 3.2 * depth, max(2.0, 0.55 * row[0] + 1.0)))
    cmap = plt.get_cmap("viridis")
    for a in tree:
        (x0, y0), (x1, y1) = pos[a["parent"]], pos[a["name"]]
        ax.annotate("", xy=(x1, y1), xytext=(x0, y0), arrowprops=dict(arrowstyle="->", color="0.55", lw=1))
        ax.text((x0 + x1) / 2, (y0 + y1) / 2 + 0.12, f"{a['knob']} {a['before']} -> {a['after']}, round {a['round']}",
                fontsize=6.5, ha="center", va="top", color="0.3")
    for name, (x, y) in pos.items():
        sr = sr_now.get(name)
        known = sr is not None and sr == sr
        ax.scatter([x], [y], s=90, color=cmap(sr) if known else "0.8", edgecolors="black", linewidths=0.6,
                   zorder=3)
        label = name.split("__")[-1] if "__" in name else name
        ax.text(x - 0.04, y - 0.2, f"{label}  {sr:.2f}" if known else label, fontsize=7, va="bottom", zorder=4)
    ax.set_xlim(-0.1, depth + 0.9)
    ax.set_ylim(row[0] - 0.4, -0.8)
    ax.axis("off")
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, 1))
    fig.colorbar(sm, ax=ax, label="success rate now", fraction=0.025, pad=0.01)
    ax.set_title(f"{title}: grid settings (left) and the settings the frontier admitted from them", fontsize=9)
    fig.tight_layout()
    return fig
