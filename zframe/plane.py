"""The geometry of one slice: pixel ``(r, c)`` <-> in-plane mm ``(u, v)`` <-> LPS mm.

Every conversion between a slice's pixels, its in-plane millimetres and patient
coordinates is written here once (:class:`SlicePlane`, from
:meth:`zframe.volume.Volume.plane`). Conventions follow DICOM:

- ``u`` runs along ``u_dir`` = the first ImageOrientationPatient triplet, the direction
  in which the **column** index ``c`` grows; ``u = c * col_spacing``;
- ``v`` runs along ``v_dir`` = the second triplet, the direction in which the **row**
  index ``r`` grows; ``v = r * row_spacing``;
- ``origin_lps`` is the centre of pixel ``(0, 0)`` (ImagePositionPatient), so
  ``lps = origin_lps + u * u_dir + v * v_dir``;
- ``spacing_mm = (row_spacing, col_spacing)`` in DICOM PixelSpacing order.

``(u, v)`` with the normal ``u_dir x v_dir`` is right-handed.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property

import numpy as np

__all__ = ["SlicePlane", "SliceStack"]


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``numpy.cross`` of two 3-vectors, its products and differences in its order (the
    same bits), without its per-call overhead (about 50 us, more under load; it ran once
    per slice plane and per symmetry candidate of every localization).

    >>> cross3(np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
    array([0., 0., 1.])
    """
    a0, a1, a2 = np.asarray(a, float).tolist()
    b0, b1, b2 = np.asarray(b, float).tolist()
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


@dataclass(frozen=True, eq=False)
class SlicePlane:
    """One slice's centre plane and pixel grid (see the module docstring).

    Attributes
    ----------
    index : int
        Slice index ``k`` in its volume.
    origin_lps : (3,) ndarray
        LPS mm of the centre of pixel (0, 0).
    u_dir, v_dir : (3,) ndarray
        Unit LPS directions of growing column index and growing row index.
    spacing_mm : (float, float)
        (row spacing, column spacing), mm.
    shape : (int, int)
        (rows, columns).

    Examples
    --------
    >>> p = SlicePlane(0, np.array([10.0, 0, 5]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]),
    ...                (0.5, 0.25), (4, 8))
    >>> p.pixel_to_uv([2.0, 4.0]).tolist(), p.pixel_to_lps([2.0, 4.0]).tolist()
    ([1.0, 1.0], [11.0, 1.0, 5.0])
    >>> p.lps_to_pixel([11.0, 1.0, 7.0]).tolist()      # projected onto the plane
    [2.0, 4.0]
    """

    index: int
    origin_lps: np.ndarray
    u_dir: np.ndarray
    v_dir: np.ndarray
    spacing_mm: tuple[float, float]
    shape: tuple[int, int]

    @cached_property
    def normal(self) -> np.ndarray:
        """Unit normal ``u_dir x v_dir`` (LPS)."""
        n = cross3(self.u_dir, self.v_dir)
        return n / np.linalg.norm(n)

    # ------------------------------------------------------------ pixel <-> uv
    def pixel_to_uv(self, rc) -> np.ndarray:
        """``(..., 2)`` pixel ``(r, c)`` -> ``(..., 2)`` in-plane ``(u, v)`` mm."""
        rc = np.asarray(rc, float)
        sr, sc = self.spacing_mm
        return np.stack([rc[..., 1] * sc, rc[..., 0] * sr], axis=-1)

    def uv_to_pixel(self, uv) -> np.ndarray:
        """``(..., 2)`` in-plane ``(u, v)`` mm -> ``(..., 2)`` pixel ``(r, c)``."""
        uv = np.asarray(uv, float)
        sr, sc = self.spacing_mm
        return np.stack([uv[..., 1] / sr, uv[..., 0] / sc], axis=-1)

    def cov_pixel_to_uv(self, cov_rc) -> np.ndarray:
        """``(..., 2, 2)`` covariances in pixel ``(r, c)`` -> in-plane ``(u, v)`` mm^2."""
        sr, sc = self.spacing_mm
        j = np.array([[0.0, sc], [sr, 0.0]])
        return j @ np.asarray(cov_rc, float) @ j.T

    # ------------------------------------------------------------ uv <-> LPS
    def uv_to_lps(self, uv) -> np.ndarray:
        """``(..., 2)`` in-plane mm -> ``(..., 3)`` LPS mm (points of the plane)."""
        uv = np.asarray(uv, float)
        return self.origin_lps + uv[..., :1] * self.u_dir + uv[..., 1:2] * self.v_dir

    def lps_to_uv(self, points_lps) -> np.ndarray:
        """``(..., 3)`` LPS mm -> ``(..., 2)`` in-plane mm of their projection on the plane."""
        d = np.asarray(points_lps, float) - self.origin_lps
        return np.stack([d @ self.u_dir, d @ self.v_dir], axis=-1)

    # ------------------------------------------------------------ pixel <-> LPS
    def pixel_to_lps(self, rc) -> np.ndarray:
        """``(..., 2)`` pixel ``(r, c)`` -> ``(..., 3)`` LPS mm."""
        return self.uv_to_lps(self.pixel_to_uv(rc))

    def lps_to_pixel(self, points_lps) -> np.ndarray:
        """``(..., 3)`` LPS mm -> ``(..., 2)`` pixel ``(r, c)`` of their projection."""
        return self.uv_to_pixel(self.lps_to_uv(points_lps))

    # ------------------------------------------------------------ lines
    def line_crossings_lps(self, points_lps, directions) -> np.ndarray:
        """Where lines (``(n, 3)`` points, ``(n, 3)`` directions, LPS) cross the plane.

        Returns ``(n, 3)`` LPS mm; NaN rows for lines parallel to the plane.
        """
        p = np.atleast_2d(np.asarray(points_lps, float))
        d = np.atleast_2d(np.asarray(directions, float))
        n = self.normal
        denom = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = ((self.origin_lps - p) @ n) / denom
        out = p + lam[:, None] * d
        out[np.abs(denom) < 1e-12] = np.nan
        return out

    def inside(self, rc, margin_px=0.0) -> np.ndarray:
        """Whether pixel positions ``(..., 2)`` lie inside the image, ``margin_px`` from
        its edge pixels' centres (a scalar or per-point array)."""
        rc = np.asarray(rc, float)
        m = np.asarray(margin_px, float)
        rows, cols = self.shape
        with np.errstate(invalid="ignore"):
            return ((rc[..., 0] >= m) & (rc[..., 0] <= rows - 1 - m)
                    & (rc[..., 1] >= m) & (rc[..., 1] <= cols - 1 - m))


@dataclass(frozen=True, eq=False)
class SliceStack:
    """The slices a localization works on after detection: each one's plane and pixels.

    What the stages after detection need of a volume, and nothing else, so that a
    caller holding single slices (a scanner streaming them) can build one without a
    :class:`~zframe.volume.Volume`.

    Attributes
    ----------
    planes : mapping slice -> SlicePlane
        Centre plane and pixel grid of each slice, keyed by its index, ascending.
    images : mapping slice -> (rows, cols) ndarray
        Each slice's pixels (the absent-tube evidence of :mod:`zframe.hypotheses`).
    thickness_mm : float
        Slice thickness, mm (is a section near a tube's end whole?).
    """

    planes: Mapping[int, SlicePlane]
    images: Mapping[int, np.ndarray]
    thickness_mm: float

    @classmethod
    def from_volume(cls, volume, slices=None) -> SliceStack:
        """The slices ``slices`` (indices, default all) of a :class:`~zframe.volume.Volume`."""
        ks = range(volume.n_slices) if slices is None else sorted(int(k) for k in slices)
        return cls({k: volume.plane(k) for k in ks}, {k: volume.voxels[k] for k in ks},
                   float(volume.slice_thickness_mm))

    @property
    def indices(self) -> tuple[int, ...]:
        """The slice indices, ascending."""
        return tuple(self.planes)

    @property
    def pixel_spacing_mm(self) -> tuple[float, float]:
        """(row, column) pixel spacing, mm (the same in every slice of a stack)."""
        return next(iter(self.planes.values())).spacing_mm
