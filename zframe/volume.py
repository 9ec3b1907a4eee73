"""The image volume passed from loading to detection, with exact slice geometry.

A :class:`Volume` is a stack of parallel 2D slices. Its voxel array is indexed
``voxels[k, r, c]`` (slice, row, column). Geometry follows DICOM exactly:

- ``row_dir`` is the LPS unit vector along which the **column index** ``c`` grows
  (the first triplet of ImageOrientationPatient);
- ``col_dir`` is the LPS unit vector along which the **row index** ``r`` grows
  (the second triplet);
- ``pixel_spacing_mm = (row_spacing, col_spacing)`` in DICOM PixelSpacing order: the
  distance between adjacent rows (along ``col_dir``), then between adjacent columns
  (along ``row_dir``);
- ``origins_lps[k]`` is the LPS position of the *centre* of pixel ``(r=0, c=0)`` of
  slice ``k`` (ImagePositionPatient). Slices keep their own origins, so gaps and uneven
  spacing are represented as they are, never assumed away.

So the centre of voxel ``(k, r, c)`` is at
``origins_lps[k] + c * col_spacing * row_dir + r * row_spacing * col_dir`` (mm, LPS).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .plane import SlicePlane

__all__ = [
    "DIRECTION_TOLERANCE",
    "MAX_POSITION_MM",
    "MAX_SPACING_MM",
    "MIN_SPACING_MM",
    "Volume",
    "direction_problem",
    "position_problem",
    "spacing_problem",
]

#: Largest accepted deviation of a direction cosine vector from unit length, and of the
#: cosine between the row and column directions from 0 (dimensionless). 1e-3 is 0.057
#: degrees from perpendicular: ten times the rounding of a 6-digit DICOM DS value, and
#: small enough that treating the grid as orthogonal moves a point 128 mm from the
#: image origin by at most 0.13 mm. The loaders (DICOM ImageOrientationPatient, NIfTI
#: and NRRD affines) and :class:`Volume` use this one value, so an image is either
#: refused by the loader with the tag named, or accepted everywhere.
DIRECTION_TOLERANCE = 1e-3

#: Plausible range of a pixel spacing, slice thickness or slice spacing, mm. An MR image
#: of a Z-frame has sub-millimetre to few-millimetre pixels and slices; a value outside
#: 0.01-50 mm is a broken or unit-confused header (metres or micrometres written as mm),
#: and would make every size-dependent kernel of detection degenerate or enormous.
MIN_SPACING_MM = 0.01
MAX_SPACING_MM = 50.0


#: Largest accepted distance of a slice origin from the patient-coordinate origin, mm.
#: Scanners put the patient origin near the magnet's isocentre, and a whole-body
#: scanner's field of view is well under 1 m; 10 m (10,000 mm) is generous. A position
#: beyond it is a broken header (or micrometres written as mm), not an MR slice.
MAX_POSITION_MM = 10_000.0


def position_problem(point_lps) -> str | None:
    """Why an LPS position (mm) is not a plausible slice origin, or None.

    >>> position_problem([0.0, -120.5, 33.0]) is None, position_problem([1e9, 0, 0])
    (True, 'is 1e+09 mm from the patient origin (more than 10000 mm is not an MR slice position)')
    """
    p = np.asarray(point_lps, float).reshape(-1)
    if p.shape != (3,) or not np.isfinite(p).all():
        return f"must be 3 finite numbers, got {p.tolist()}"
    d = float(np.linalg.norm(p))
    if d > MAX_POSITION_MM:
        return f"is {d:.4g} mm from the patient origin (more than {MAX_POSITION_MM:g} mm is not an MR slice position)"
    return None


def spacing_problem(value_mm) -> str | None:
    """Why ``value_mm`` is not a plausible pixel spacing / slice thickness (mm), or None.

    >>> spacing_problem(0.5) is None, spacing_problem(2e-5)
    (True, '2e-05 mm is outside the plausible range 0.01 to 50 mm')
    """
    try:
        v = float(value_mm)
    except (TypeError, ValueError):
        return f"{value_mm!r} is not a number"
    if not np.isfinite(v):
        return f"{v} is not a finite number"
    if not MIN_SPACING_MM <= v <= MAX_SPACING_MM:
        return f"{v:.4g} mm is outside the plausible range {MIN_SPACING_MM:g} to {MAX_SPACING_MM:g} mm"
    return None


def direction_problem(row_dir, col_dir) -> str | None:
    """Why two direction cosine vectors are not an orthonormal pair within
    :data:`DIRECTION_TOLERANCE`, or None.

    >>> direction_problem([1, 0, 0], [0, 1, 0]) is None
    True
    >>> direction_problem([1, 0, 0], [np.sin(np.radians(0.3)), np.cos(np.radians(0.3)), 0])
    'the row and column directions are 89.700 degrees apart (|cos| = 0.00524 > 0.001 tolerated), not perpendicular'
    """
    row = np.asarray(row_dir, float).reshape(-1)
    col = np.asarray(col_dir, float).reshape(-1)
    for name, v in (("row", row), ("column", col)):
        if v.shape != (3,) or not np.isfinite(v).all():
            return f"the {name} direction must be 3 finite numbers, got {v.tolist()}"
        n = float(np.linalg.norm(v))
        if abs(n - 1.0) > DIRECTION_TOLERANCE:
            return f"the {name} direction has length {n:.6g}, not 1 (tolerance {DIRECTION_TOLERANCE:g})"
    cos = float(row @ col) / float(np.linalg.norm(row) * np.linalg.norm(col))
    if abs(cos) > DIRECTION_TOLERANCE:
        angle = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
        return (f"the row and column directions are {angle:.3f} degrees apart (|cos| = {abs(cos):.3g} > "
                f"{DIRECTION_TOLERANCE:g} tolerated), not perpendicular")
    return None


@dataclass(frozen=True, eq=False)
class Volume:
    """A stack of parallel slices with per-slice LPS geometry (see module docstring).

    Examples
    --------
    >>> import numpy as np
    >>> vol = Volume(np.zeros((2, 3, 4), np.float32),
    ...              origins_lps=np.array([[0., 0., 0.], [0., 0., 2.]]),
    ...              row_dir=np.array([1., 0., 0.]), col_dir=np.array([0., 1., 0.]),
    ...              pixel_spacing_mm=(0.5, 0.25), slice_thickness_mm=2.0)
    >>> vol.pixel_to_lps(1, 2.0, 3.0).tolist()   # slice 1, row 2, column 3
    [0.75, 1.0, 2.0]
    >>> vol.normal.tolist(), vol.slice_positions_mm.tolist()
    ([0.0, 0.0, 1.0], [0.0, 2.0])
    """

    voxels: np.ndarray
    origins_lps: np.ndarray
    row_dir: np.ndarray
    col_dir: np.ndarray
    pixel_spacing_mm: tuple[float, float]
    slice_thickness_mm: float
    source: str = "<memory>"
    meta: dict = field(default_factory=dict)
    warnings: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.source, str):
            raise TypeError(f"Volume source must be a str, got {type(self.source).__name__}")
        if not isinstance(self.voxels, np.ndarray):
            raise TypeError(f"{self.source}: voxels must be a numpy array, got {type(self.voxels).__name__}")
        vox = self.voxels
        if vox.dtype.kind not in "iuf":
            raise TypeError(f"{self.source}: voxels must hold real numbers (integer or float), got dtype {vox.dtype}")
        if vox.ndim != 3 or min(vox.shape) < 1:
            raise ValueError(f"{self.source}: voxels must be 3D (slices, rows, cols), none empty, got {vox.shape}")
        origins = _real_array(self.origins_lps, "origins_lps", self.source)
        if origins.size % 3 or origins.reshape(-1, 3).shape[0] != vox.shape[0]:
            raise ValueError(
                f"{self.source}: origins_lps must be one LPS point per slice, shape ({vox.shape[0]}, 3); "
                f"got shape {origins.shape}"
            )
        origins = origins.reshape(-1, 3)
        if not np.isfinite(origins).all():
            raise ValueError(f"{self.source}: origins_lps must be finite")
        far = int(np.argmax(np.linalg.norm(origins, axis=1)))
        problem = position_problem(origins[far])
        if problem is not None:
            raise ValueError(f"{self.source}: slice {far}'s origin {problem}")
        row = _real_array(self.row_dir, "row_dir", self.source)
        col = _real_array(self.col_dir, "col_dir", self.source)
        problem = direction_problem(row, col)
        if problem is not None:
            raise ValueError(f"{self.source}: row_dir / col_dir: {problem}; sheared grids are not supported")
        spacing = _real_array(self.pixel_spacing_mm, "pixel_spacing_mm", self.source).reshape(-1)
        if spacing.shape != (2,):
            raise ValueError(f"{self.source}: pixel_spacing_mm must be (row, column) spacing, got {self.pixel_spacing_mm!r}")
        for name, value in (("pixel_spacing_mm[0] (row)", spacing[0]), ("pixel_spacing_mm[1] (column)", spacing[1]),
                            ("slice_thickness_mm", _real_scalar(self.slice_thickness_mm, "slice_thickness_mm",
                                                                 self.source))):
            problem = spacing_problem(value)
            if problem is not None:
                raise ValueError(f"{self.source}: {name}: {problem}")
        sr, sc = float(spacing[0]), float(spacing[1])
        if not isinstance(self.meta, dict):
            raise TypeError(f"{self.source}: meta must be a dict, got {type(self.meta).__name__}")
        warnings = self.warnings if self.warnings is not None else ()
        warnings = (warnings,) if isinstance(warnings, str) else tuple(warnings)
        if not all(isinstance(w, str) for w in warnings):
            raise TypeError(f"{self.source}: warnings must be strings")
        object.__setattr__(self, "warnings", warnings)
        object.__setattr__(self, "origins_lps", origins)
        object.__setattr__(self, "row_dir", row / np.linalg.norm(row))
        object.__setattr__(self, "col_dir", col / np.linalg.norm(col))
        object.__setattr__(self, "pixel_spacing_mm", (sr, sc))
        object.__setattr__(self, "slice_thickness_mm", float(self.slice_thickness_mm))

    # ---------------------------------------------------------------- geometry
    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.voxels.shape)  # type: ignore[return-value]

    @property
    def n_slices(self) -> int:
        return int(self.voxels.shape[0])

    @property
    def normal(self) -> np.ndarray:
        """Unit slice normal in LPS, ``row_dir x col_dir`` (DICOM convention)."""
        n = np.cross(self.row_dir, self.col_dir)
        return n / np.linalg.norm(n)

    @property
    def slice_positions_mm(self) -> np.ndarray:
        """Signed position of each slice plane along :attr:`normal`, mm."""
        return self.origins_lps @ self.normal

    @property
    def slice_spacing_mm(self) -> float | None:
        """Median centre-to-centre slice distance (mm); ``None`` for a single slice."""
        if self.n_slices < 2:
            return None
        return float(np.median(np.abs(np.diff(self.slice_positions_mm))))

    def pixel_to_lps(self, k, r, c) -> np.ndarray:
        """LPS (mm) of sub-pixel position ``(r, c)`` in slice ``k``; broadcasts over arrays
        (``k`` too: one call for centres on many slices). For one slice, the same as
        ``self.plane(k).pixel_to_lps``."""
        sr, sc = self.pixel_spacing_mm
        k = np.asarray(k, int)
        r = np.asarray(r, float)[..., None]
        c = np.asarray(c, float)[..., None]
        return self.origins_lps[k] + c * sc * self.row_dir + r * sr * self.col_dir

    def lps_to_pixel(self, k: int, points_lps) -> np.ndarray:
        """In-plane ``(r, c)`` pixel coordinates of LPS points projected on slice ``k``
        (:meth:`zframe.plane.SlicePlane.lps_to_pixel` of ``self.plane(k)``)."""
        return self.plane(k).lps_to_pixel(points_lps)

    def digest(self) -> bytes:
        """A 16-byte fingerprint of the voxels and the slice geometry: equal for the same
        images (a reload, a copied file), different when any voxel or placement differs."""
        import hashlib

        h = hashlib.blake2b(digest_size=16)
        for a in (self.voxels, self.origins_lps, self.row_dir, self.col_dir, np.asarray(self.pixel_spacing_mm, float)):
            h.update(repr(np.shape(a)).encode())
            h.update(np.ascontiguousarray(a).tobytes())
        return h.digest()

    def plane(self, k: int) -> SlicePlane:
        """Slice ``k``'s centre plane and pixel grid: every pixel <-> in-plane mm <-> LPS
        conversion of that slice (see :class:`zframe.plane.SlicePlane`)."""
        k = int(k)
        if not 0 <= k < self.n_slices:
            raise IndexError(f"slice {k} is outside 0..{self.n_slices - 1}")
        return SlicePlane(k, self.origins_lps[k].copy(), self.row_dir, self.col_dir, self.pixel_spacing_mm,
                          (int(self.voxels.shape[1]), int(self.voxels.shape[2])))

    @property
    def affine_kji_to_lps(self) -> np.ndarray:
        """4x4 mapping array index ``(k, r, c, 1)`` to LPS, for evenly spaced slices.

        Raises ``ValueError`` when slice origins are not evenly spaced along one
        direction (then use :meth:`pixel_to_lps`, which is exact for every slice).
        """
        sr, sc = self.pixel_spacing_mm
        m = np.eye(4)
        if self.n_slices > 1:
            steps = np.diff(self.origins_lps, axis=0)
            if np.abs(steps - steps[0]).max() > 1e-3:
                raise ValueError(f"{self.source}: slices are not evenly spaced; no single affine")
            m[:3, 0] = steps[0]
        else:
            m[:3, 0] = self.normal * (self.slice_thickness_mm or 1.0)
        m[:3, 1] = self.col_dir * sr
        m[:3, 2] = self.row_dir * sc
        m[:3, 3] = self.origins_lps[0]
        return m


def _real_array(value, name: str, source: str) -> np.ndarray:
    """``value`` as a float array; TypeError naming ``name`` for anything but real numbers
    (complex, text, booleans, None)."""
    a = np.asarray(value)
    if a.dtype.kind not in "iuf":
        raise TypeError(f"{source}: {name} must be real numbers, got {value!r}")
    return a.astype(float)


def _real_scalar(value, name: str, source: str) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{source}: {name} must be a real number (mm), got {value!r}")
    return float(value)
