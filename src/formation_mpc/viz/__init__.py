"""Figures. Every function returns a `matplotlib.figure.Figure` built without pyplot (no global state, no GUI
backend needed); save it with `save_figure`."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from matplotlib.figure import Figure

#: The figure file formats the CLI offers (`--format`).
FORMATS = ("png", "pdf", "svg")


def save_figure(fig: Figure, path: str | Path, dpi: int = 150) -> Path:
    """Write fig to path (format from the suffix) atomically, creating parent directories; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes it private; the file gets the usual mode
        with os.fdopen(fd, "wb") as f:
            fig.savefig(f, dpi=dpi, format=path.suffix.lstrip(".") or "png")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask
