"""The one way a figure is made and written: the headless Agg backend, parent folders made, the figure closed.

    plt = pyplot()
    fig, ax = plt.subplots()
    ...
    save_figure(fig, out / "actions.png")

matplotlib is imported on first use, not at import time: it costs about half a second, and most commands
(``pldpo generate``, ``pldpo train``) draw nothing.
"""

from __future__ import annotations

from pathlib import Path


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend (no display needed)."""
    import matplotlib  # start-up time: imported only when a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # start-up time, as above

    return plt


def save_figure(fig, path: str | Path, *, dpi: int = 110, tight_layout: bool = False,
                tight_bbox: bool = False) -> Path:
    """Write ``fig`` as PNG at ``path`` (parents created) and close it; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if tight_layout:
        fig.tight_layout()
    fig.savefig(path, dpi=dpi, bbox_inches="tight" if tight_bbox else None)
    pyplot().close(fig)
    return path
