"""What every figure shares: the figure itself, its atomic PNG file, frequency labels.

A figure is a :class:`matplotlib.figure.Figure` rendered by the Agg canvas: no pyplot, no
display, the global matplotlib backend untouched. Its PNG is written atomically by
:func:`qubic_cl.io.atomic_write`, so a figure file is either complete or absent.
"""
from __future__ import annotations

from pathlib import Path

from ..io import atomic_write

__all__ = ["STOKES", "UNSEEN", "new_figure", "save_png"]

#: Names of the Stokes parameters, in the order of the maps' second-to-last axis.
STOKES = ("I", "Q", "U")
#: healpy's ``UNSEEN`` value of pixels without data (kept here so that importing the
#: figures does not import healpy).
UNSEEN = -1.6375e30


def new_figure(figsize):
    """An empty figure of ``figsize`` (width, height) [inch], constrained layout, attached
    to an Agg canvas."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_png(fig, path, dpi: int = 110) -> Path:
    """Write ``fig`` as the PNG file ``path`` at ``dpi`` [dot per inch], atomically,
    creating the folder; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)

    def write(tmp):
        # the temporary name ends in ".part": the format must be explicit
        fig.savefig(tmp, format="png", dpi=dpi)
    return atomic_write(path, write)
