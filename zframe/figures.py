"""Matplotlib figures rendered to PNG without pyplot's process-wide state.

Every figure zframe draws (the QA report, the benchmark report) is a
:class:`matplotlib.figure.Figure` drawn on its own ``FigureCanvasAgg``: no backend is
selected for the process and no figure is registered with pyplot, so a program that
uses zframe keeps its own plotting setup.
"""

from __future__ import annotations

import base64
import io

__all__ = ["png_bytes", "png_data_uri"]


def png_bytes(fig, dpi: int = 100, tight: bool = False) -> bytes:
    """Render a :class:`matplotlib.figure.Figure` to PNG bytes on an Agg canvas.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
    dpi : int
        Pixels per inch of the PNG.
    tight : bool
        Crop to the drawn content (``bbox_inches="tight"``).

    Returns
    -------
    bytes

    Examples
    --------
    >>> from matplotlib.figure import Figure
    >>> fig = Figure(figsize=(1, 1))
    >>> _ = fig.add_subplot().plot([0, 1], [0, 1])
    >>> png_bytes(fig)[:4]
    b'\\x89PNG'
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, **({"bbox_inches": "tight"} if tight else {}))
    return buf.getvalue()


def png_data_uri(fig, dpi: int = 100, tight: bool = False) -> str:
    """The figure as a ``data:image/png;base64,...`` URI (for self-contained HTML)."""
    return "data:image/png;base64," + base64.b64encode(png_bytes(fig, dpi, tight)).decode("ascii")
