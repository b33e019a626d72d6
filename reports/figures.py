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
