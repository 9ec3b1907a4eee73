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

__all__ = ["Volume"]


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
        vox = np.asarray(self.voxels)
        if vox.ndim != 3:
            raise ValueError(f"{self.source}: voxels must be 3D (slices, rows, cols), got {vox.shape}")
        origins = np.asarray(self.origins_lps, float).reshape(-1, 3)
        if origins.shape[0] != vox.shape[0]:
            raise ValueError(
                f"{self.source}: {origins.shape[0]} slice origins for {vox.shape[0]} slices"
            )
        row = np.asarray(self.row_dir, float)
        col = np.asarray(self.col_dir, float)
        for name, v in (("row_dir", row), ("col_dir", col)):
            if v.shape != (3,) or not np.isfinite(v).all() or abs(np.linalg.norm(v) - 1) > 1e-3:
                raise ValueError(f"{self.source}: {name} must be a unit 3-vector, got {v.tolist()}")
        if abs(row @ col) > 1e-3:
            raise ValueError(
                f"{self.source}: image rows and columns are not perpendicular "
                f"(cos = {row @ col:.4f}); sheared in-plane grids are not supported"
            )
        sr, sc = (float(s) for s in self.pixel_spacing_mm)
        if not (sr > 0 and sc > 0 and np.isfinite(sr) and np.isfinite(sc)):
            raise ValueError(f"{self.source}: pixel spacing must be positive, got {self.pixel_spacing_mm}")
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

    def slice_to_lps(self, k: int) -> np.ndarray:
        """4x4 matrix mapping homogeneous ``(c, r, 0, 1)`` of slice ``k`` to LPS mm."""
        sr, sc = self.pixel_spacing_mm
        m = np.eye(4)
        m[:3, 0] = self.row_dir * sc
        m[:3, 1] = self.col_dir * sr
        m[:3, 2] = self.normal
        m[:3, 3] = self.origins_lps[k]
        return m

    def pixel_to_lps(self, k, r, c) -> np.ndarray:
        """LPS (mm) of sub-pixel position ``(r, c)`` in slice ``k``; broadcasts over arrays."""
        sr, sc = self.pixel_spacing_mm
        k = np.asarray(k, int)
        r = np.asarray(r, float)[..., None]
        c = np.asarray(c, float)[..., None]
        return self.origins_lps[k] + c * sc * self.row_dir + r * sr * self.col_dir

    def lps_to_pixel(self, k: int, points_lps) -> np.ndarray:
        """In-plane ``(r, c)`` pixel coordinates of LPS points projected on slice ``k``."""
        sr, sc = self.pixel_spacing_mm
        d = np.asarray(points_lps, float) - self.origins_lps[k]
        return np.stack([d @ self.col_dir / sr, d @ self.row_dir / sc], axis=-1)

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

    def subset(self, indices) -> Volume:
        """A new Volume holding only the given slice indices (order kept)."""
        idx = np.asarray(indices, int)
        return Volume(
            self.voxels[idx],
            self.origins_lps[idx],
            self.row_dir,
            self.col_dir,
            self.pixel_spacing_mm,
            self.slice_thickness_mm,
            self.source,
            dict(self.meta),
            self.warnings,
        )
