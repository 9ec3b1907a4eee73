"""One-parameter sweeps of the imaging conditions (group ``sweeps``)."""

from __future__ import annotations

from typing import Callable

from ..method_grid import grid
from ..registry import Condition, Study, register_study


def sweep(name: str, title: str, parameter: str, unit: str, values, make: Callable[[float], dict],
          scenario: str | None = None, note: str = "", log_x: bool = False) -> Study:
    """A study that varies one scenario parameter, each method with the robust fit and the
    flipping centre method (``localize``'s defaults).

    Parameters
    ----------
    name, title : str
        Study name and report title.
    parameter, unit : str
        Swept parameter (``results.csv`` ``parameter`` column) and its unit.
    values : sequence of float
        Values, in report order.
    make : callable
        ``value -> scenario overrides``.
    scenario : str, optional
        Scenario of every condition (default: the run's ``--scenario``).
    note : str
        Sentence appended to the description.
    log_x : bool
        Logarithmic parameter axis in the figure.
    """
    variants = grid(robust=True, centre_method="flip")
    conds = tuple(Condition(f"{parameter}={v:g}", variants, scenario, make(v), parameter, float(v)) for v in values)
    vals = ", ".join(f"{v:g}" for v in values)
    return Study(
        name, title,
        f"Error against {title.lower()} ({parameter} = {vals} {unit}), each method with the robust fit and "
        f"the flipping centre method, on the {'`' + scenario + '`' if scenario else 'run'} scenario otherwise unchanged. {note}".strip(),
        conds, layout="parameter", figures=("parameter",), groups=("sweeps",), x_label=parameter, log_x=log_x,
    )


register_study(sweep("sweep-snr", "Noise (SNR)", "snr", "(signal / noise sigma)", (5, 10, 20, 40, 80),
                     lambda v: {"snr": float(v)}, log_x=True))
register_study(sweep("sweep-pixel", "Pixel size", "pixel_mm", "mm", (0.25, 0.5, 0.75, 1.0, 1.5),
                     lambda v: {"pixel_spacing_mm": [float(v), float(v)], "rows": int(round(128 / v)),
                                "cols": int(round(128 / v))},
                     note="The matrix is resized to keep the 128 mm field of view."))
register_study(sweep("sweep-thickness", "Slice thickness", "thickness_mm", "mm", (1.0, 2.0, 3.0, 4.0, 5.0),
                     lambda v: {"slice_thickness_mm": float(v)}))
register_study(sweep("sweep-tilt", "Frame tilt", "max_tilt_deg", "deg", (0.0, 5.0, 10.0, 20.0, 30.0),
                     lambda v: {"max_tilt_deg": float(v)},
                     note="The tilt of each trial is drawn uniformly over the cone of this half-angle."))
register_study(sweep("sweep-radius", "Tube radius", "tube_radius_mm", "mm", (1.5, 2.0, 3.0, 4.0, 5.0),
                     lambda v: {"tube_radius_mm": float(v)}))
register_study(sweep("sweep-bubble", "Bubble size", "bubble_radius_mm", "mm", (0.5, 1.0, 1.5, 2.0, 2.5),
                     lambda v: {"bubbles": [{"tube": "P1", "at": 0.5, "radius_mm": float(v)},
                                            {"tube": "P4", "at": 0.55, "radius_mm": float(0.6 * v)}]},
                     scenario="bubbles",
                     note="Bubble radius in tube P1; the bubble in P4 is 0.6 times as large."))
