"""Figures. Every function returns a `matplotlib.figure.Figure` built without pyplot (no global state, no GUI
backend needed); save it with `save_figure`."""

from __future__ import annotations

from pathlib import Path

from matplotlib.figure import Figure


def save_figure(fig: Figure, path: str | Path, dpi: int = 120) -> Path:
    """Write fig to path (format from the suffix), creating parent directories; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path
