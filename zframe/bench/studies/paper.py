"""The seed paper's experiments: Table 2 (methods), Table 3 (flipping), Fig. 6 (number of
images), Table 1 (relative motion) and Fig. 5 (error distribution)."""

from __future__ import annotations

import numpy as np

from ..method_grid import grid
from ..registry import Condition, Study, register_study

#: Each solver with ``localize``'s default robust fit and flipping centre method.
DEFAULT_FLIP = grid(robust=True, centre_method="flip")
#: Slice counts of the ``n-slices`` study, chosen from one scan of ``max(N_SLICES)`` slices.
N_SLICES = (3, 4, 5, 6, 7, 9)


def evenly(n: int, total: int) -> tuple[int, ...]:
    """``n`` slice indices spread evenly over ``total`` slices: ``round(linspace(0, total - 1, n))``.

    Examples
    --------
    >>> evenly(3, 9)
    (0, 4, 8)
    """
    return tuple(int(i) for i in np.unique(np.linspace(0, total - 1, n).round().astype(int)))


@register_study
def methods() -> Study:
    return Study(
        "methods", "Methods (paper Table 2)",
        "`multi-slice`, `line-fit` and `single-image` localized on the same images, each with and "
        "without the robust outlier-rejecting wrapper (`robust` / `plain`) and with the flipping (`flip`) "
        "and plain intensity-centroid (`centroid`) centre methods.",
        (Condition("all slices", grid()),),
        layout="compare", figures=("box", "cdf"), groups=("paper",), headline=True,
    )


@register_study
def flipping() -> Study:
    return Study(
        "flipping", "Flipping centre method (paper Table 3)",
        "Each method, plain and robust, with and without the flipping centre method on scans whose "
        "blobs are damaged: "
        "the `bubbles` scenario (air bubbles in tubes P1 and P4) and the `partial` scenario (a slab "
        "reaching past the tube ends, a partly filled and a missing tube).",
        (Condition("bubbles", grid(), "bubbles"), Condition("partial", grid(), "partial")),
        layout="compare", figures=("bars",), groups=("paper",),
    )


@register_study
def n_slices() -> Study:
    total = max(N_SLICES)
    return Study(
        "n-slices", "Number of images (paper Fig. 6)",
        f"One {total}-slice scan per trial; the localization uses n = {', '.join(map(str, N_SLICES))} "
        f"slices spread evenly over it (indices `round(linspace(0, {total - 1}, n))`), so every n is "
        "compared on the same images. Robust fit, flipping centre method (`localize`'s defaults).",
        tuple(
            Condition(f"n={n}", DEFAULT_FLIP, None, {"n_slices": total}, "n_slices", float(n),
                      evenly(n, total))
            for n in N_SLICES
        ),
        layout="parameter", figures=("parameter",), groups=("paper",), x_label="number of slices used",
    )


@register_study
def relative_motion() -> Study:
    flip = DEFAULT_FLIP
    return Study(
        "relative-motion", "Relative motion (paper Table 1)",
        "The same frame scanned at a random base pose B and after a known move M given in the frame's "
        "own base coordinates (moved pose A = B M; rotations about the frame z axis through the frame "
        "centre), each scan with its own noise, the field of view re-centred on the moved frame. The "
        "recovered move is M_est = B_est^-1 A_est. Errors: translation |t(M_est) - t(M)|, rotation "
        "angle of R(M)^T R(M_est), TRE |M_est(p) - M(p)|, and the paper's scalar errors "
        "(manufacturing parameter minus registration result): displacement | |t(M_est)| - |t(M)| | "
        "and angle | angle(M_est) - angle(M) |. Robust fit, flipping centre method.",
        (
            Condition("translate 85 mm", flip, measure="relative", move=((85.0, 0.0, 0.0), 0.0)),
            Condition("rotate 5 deg", flip, measure="relative", move=((0.0, 0.0, 0.0), 5.0)),
            Condition("rotate 10 deg", flip, measure="relative", move=((0.0, 0.0, 0.0), 10.0)),
            Condition("rotate 15 deg", flip, measure="relative", move=((0.0, 0.0, 0.0), 15.0)),
        ),
        layout="relative", figures=("relative",), groups=("paper",),
    )


@register_study
def distribution() -> Study:
    return Study(
        "distribution", "Error distribution (paper Fig. 5)",
        "Cumulative distribution of the errors of each method with the robust fit and the flipping "
        "centre method (`localize`'s defaults).",
        (Condition("all slices", DEFAULT_FLIP),),
        layout="compare", figures=("cdf",),
    )
