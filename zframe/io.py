"""Reading and writing image volumes: DICOM (folders, single and multi-frame files),
NIfTI and NRRD, always into a :class:`~zframe.volume.Volume` with exact LPS geometry.

Everything the loaders cannot use raises :class:`~zframe.errors.InputError` with the
file, the tag and what to do. Everything they can use but that deserves attention (a
skipped corrupt file, a gap between slices, duplicates) is recorded in
``Volume.warnings``.

Output helpers write files atomically (temporary file + rename in the same folder) and
never replace an existing file unless asked.
"""

from __future__ import annotations

import datetime as _dt
import logging
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .volume import Volume

__all__ = [
    "MultipleSeriesError",
    "SeriesInfo",
    "format_ds",
    "list_series",
    "load",
    "write_dicom_series",
    "write_nifti",
    "write_output",
]

log = logging.getLogger(__name__)

_MR_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.4"
_ENHANCED_MR_STORAGE = "1.2.840.10008.5.1.4.1.1.4.1"
_DIR_TOL = 1e-3  # max difference between unit direction cosines still called "parallel"
_POS_TOL_MM = 1e-3

# Which pip package decodes which compressed transfer syntax (pydicom's pixel handlers).
_DECODER_HINTS = {
    "1.2.840.10008.1.2.4.50": "pylibjpeg pylibjpeg-libjpeg",
    "1.2.840.10008.1.2.4.51": "pylibjpeg pylibjpeg-libjpeg",
    "1.2.840.10008.1.2.4.57": "pylibjpeg pylibjpeg-libjpeg",
    "1.2.840.10008.1.2.4.70": "pylibjpeg pylibjpeg-libjpeg",
    "1.2.840.10008.1.2.4.80": "pylibjpeg pylibjpeg-libjpeg",
    "1.2.840.10008.1.2.4.81": "pylibjpeg pylibjpeg-libjpeg",
    "1.2.840.10008.1.2.4.90": "pylibjpeg pylibjpeg-openjpeg",
    "1.2.840.10008.1.2.4.91": "pylibjpeg pylibjpeg-openjpeg",
    "1.2.840.10008.1.2.4.201": "pylibjpeg pylibjpeg-openjpeg",
    "1.2.840.10008.1.2.4.202": "pylibjpeg pylibjpeg-openjpeg",
    "1.2.840.10008.1.2.4.203": "pylibjpeg pylibjpeg-openjpeg",
    "1.2.840.10008.1.2.5": "pylibjpeg pylibjpeg-rle (or numpy-only RLE support in pydicom)",
}


# ============================================================================ loading


def load(path: str | os.PathLike, series: str | None = None) -> Volume:
    """Load an image volume with its voxel -> LPS geometry.

    Parameters
    ----------
    path : path-like
        A folder of DICOM files (searched recursively; other files are ignored and
        counted), a single DICOM file (classic or multi-frame Enhanced MR), a NIfTI
        file (``.nii``, ``.nii.gz``) or an NRRD file (``.nrrd``, ``.nhdr``).
    series : str, optional
        SeriesInstanceUID to pick when a DICOM folder holds several series.

    Returns
    -------
    Volume
        Slices sorted by position along the slice normal (never by file name or
        InstanceNumber), real-world values (RescaleSlope/Intercept applied), float32.

    Raises
    ------
    InputError
        Missing path, no usable images, several series without ``series=``
        (:class:`MultipleSeriesError`), inconsistent slices, undecodable pixel data.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file or folder")
    name = p.name.lower()
    if p.is_dir():
        return _load_dicom_folder(p, series)
    if name.endswith((".nii", ".nii.gz")):
        return _load_nifti(p)
    if name.endswith((".nrrd", ".nhdr")):
        return _load_nrrd(p)
    return _load_dicom_files([p], source=str(p), series=series)


@dataclass(frozen=True)
class SeriesInfo:
    """One DICOM series found in a folder."""

    uid: str
    description: str
    files: tuple[Path, ...]
    n_slices: int

    def __str__(self) -> str:
        desc = self.description or "(no description)"
        return f"{self.uid}  {desc!r}  {self.n_slices} slice(s)"


class MultipleSeriesError(InputError):
    """A folder holds several image series and none was chosen (``series=``)."""

    def __init__(self, folder: Path, series: list[SeriesInfo]):
        self.folder = folder
        self.series = series
        listing = "\n".join(f"  {s}" for s in series)
        super().__init__(
            f"{folder}: holds {len(series)} image series; choose one with --series UID:\n{listing}"
        )


@dataclass
class _Scan:
    """Headers of a folder: what was found, before any pixel data is read."""

    series: dict[str, list] = field(default_factory=dict)  # uid -> [(path, dataset)]
    non_dicom: list[Path] = field(default_factory=list)
    corrupt: list[tuple[Path, str]] = field(default_factory=list)
    no_pixels: int = 0


def _scan_folder(folder: Path) -> _Scan:
    import pydicom
    from pydicom.errors import InvalidDicomError

    scan = _Scan()
    files = sorted(f for f in folder.rglob("*") if f.is_file())
    for f in files:
        try:
            ds = pydicom.dcmread(f, stop_before_pixels=True)
        except InvalidDicomError:
            scan.non_dicom.append(f)
            continue
        except Exception as exc:  # truncated or otherwise unreadable DICOM
            scan.corrupt.append((f, _short(exc)))
            continue
        if "SOPClassUID" not in ds and "Rows" not in ds:
            scan.non_dicom.append(f)
            continue
        if "Rows" not in ds:  # DICOMDIR, structured reports, presentation states ...
            if _is_image_sop_class(ds):  # an image whose header is cut short
                scan.corrupt.append((f, "truncated: the image header ends before Rows (0028,0010)"))
            else:
                scan.no_pixels += 1
            continue
        uid = str(ds.get("SeriesInstanceUID", "") or "(no SeriesInstanceUID)")
        scan.series.setdefault(uid, []).append((f, ds))
    return scan


def _is_image_sop_class(ds) -> bool:
    """True when the dataset's SOP class (in the dataset or its file meta) is an image
    storage class, so a header without Rows means the file was cut short."""
    meta = getattr(ds, "file_meta", None)
    for uid in (ds.get("SOPClassUID", None), getattr(meta, "MediaStorageSOPClassUID", None) if meta else None):
        try:
            if "Image Storage" in str(getattr(uid, "name", "") or ""):
                return True
        except Exception:  # a garbage UID value
            continue
    return False


def list_series(folder: str | os.PathLike) -> list[SeriesInfo]:
    """The image series in a DICOM folder (recursive), largest first."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder")
    scan = _scan_folder(folder)
    return _series_infos(scan)


def _series_infos(scan: _Scan) -> list[SeriesInfo]:
    out = []
    for uid, items in scan.series.items():
        ds0 = items[0][1]
        n = sum(_frames_count(ds) for _, ds in items)
        out.append(SeriesInfo(uid, str(ds0.get("SeriesDescription", "")), tuple(p for p, _ in items), n))
    return sorted(out, key=lambda s: -s.n_slices)


def _load_dicom_folder(folder: Path, series: str | None) -> Volume:
    scan = _scan_folder(folder)
    notes = []
    if scan.non_dicom:
        notes.append(f"ignored {len(scan.non_dicom)} non-DICOM file(s)")
    if not scan.series:
        what = []
        if scan.non_dicom:
            what.append(f"{len(scan.non_dicom)} non-DICOM file(s)")
        if scan.corrupt:
            what.append(f"{len(scan.corrupt)} unreadable DICOM file(s) ({_name_list(p for p, _ in scan.corrupt)})")
        if scan.no_pixels:
            what.append(f"{scan.no_pixels} DICOM file(s) without images")
        found = ", ".join(what) if what else "no files at all"
        raise InputError(f"{folder}: no DICOM images found ({found}); point zframe at the series folder")
    infos = _series_infos(scan)
    if series is not None:
        chosen = [s for s in infos if s.uid == series]
        if not chosen:
            listing = "\n".join(f"  {s}" for s in infos)
            raise InputError(f"{folder}: no series with SeriesInstanceUID {series}; found:\n{listing}")
        info = chosen[0]
    elif len(infos) > 1:
        raise MultipleSeriesError(folder, infos)
    else:
        info = infos[0]
    warnings = [f"{folder}: {n}" for n in notes]
    for f, why in scan.corrupt:
        warnings.append(f"skipped unreadable DICOM file {f} ({why})")
    vol = _load_dicom_files(list(info.files), source=str(folder), series=None, headers=dict(scan.series[info.uid]))
    return _with_warnings(vol, warnings)


def _load_dicom_files(files, source, series=None, headers=None) -> Volume:
    import pydicom

    slices = []  # (position_along_normal, origin, image2d, path)
    geometry = None
    warnings: list[str] = []
    thickness = None
    meta: dict = {}
    for f in files:
        try:
            ds = pydicom.dcmread(f)
        except Exception as exc:
            if len(files) == 1:
                raise InputError(f"{f}: not a readable DICOM file ({_short(exc)})") from None
            warnings.append(f"skipped unreadable DICOM file {f} ({_short(exc)})")
            continue
        if series is not None and str(ds.get("SeriesInstanceUID", "")) != series:
            raise InputError(f"{f}: SeriesInstanceUID is {ds.get('SeriesInstanceUID')}, not {series}")
        try:
            if "PerFrameFunctionalGroupsSequence" in ds:
                frames, geo, th = _enhanced_frames(ds, f)
            else:
                frames, geo, th = _classic_frame(ds, f)
        except _UnreadablePixels as exc:  # truncated / corrupt pixel data among good files
            if len(files) == 1:
                raise
            warnings.append(f"skipped unreadable DICOM file {f} ({exc.reason})")
            continue
        if not meta:
            meta = {
                "format": "dicom",
                "SeriesInstanceUID": str(ds.get("SeriesInstanceUID", "")),
                "SeriesDescription": str(ds.get("SeriesDescription", "")),
                "FrameOfReferenceUID": str(ds.get("FrameOfReferenceUID", "")),
                "Modality": str(ds.get("Modality", "")),
            }
        if geometry is None:
            geometry = (geo, f)
        else:
            _check_same_geometry(geometry, geo, f)
        thickness = thickness if thickness is not None else th
        slices.extend((origin, img, f, idx) for idx, (origin, img) in enumerate(frames))
    if not slices:
        raise InputError(f"{source}: no readable DICOM image in {len(files)} file(s)")
    (row_dir, col_dir, spacing, _shape), _ = geometry
    normal = np.cross(row_dir, col_dir)
    normal /= np.linalg.norm(normal)
    positions = np.array([s[0] @ normal for s in slices])
    order = np.argsort(positions, kind="stable")
    slices = [slices[i] for i in order]
    positions = positions[order]
    # Duplicates: same plane twice (e.g. a re-export next to the original).
    keep = [0]
    for i in range(1, len(slices)):
        if abs(positions[i] - positions[keep[-1]]) < _POS_TOL_MM:
            warnings.append(
                f"duplicate slice at {positions[i]:.3f} mm along the normal: kept "
                f"{slices[keep[-1]][2].name}, ignored {slices[i][2].name}"
            )
        else:
            keep.append(i)
    slices = [slices[i] for i in keep]
    positions = positions[keep]
    warnings.extend(_spacing_warnings(positions, source))
    voxels = np.stack([s[1] for s in slices]).astype(np.float32)
    voxels, nan_warning = _clean_nans(voxels, source)
    warnings.extend(nan_warning)
    origins = np.array([s[0] for s in slices])
    if thickness is None or thickness <= 0:
        thickness = float(np.median(np.diff(positions))) if len(positions) > 1 else 1.0
        warnings.append(f"{source}: no SliceThickness; assuming {thickness:.3g} mm")
    meta["files"] = [str(s[2]) for s in slices]
    return Volume(voxels, origins, row_dir, col_dir, spacing, thickness, source, meta, tuple(warnings))


def _classic_frame(ds, path):
    geo = _plane_geometry(ds, path, ds)
    ipp = _vector(ds, "ImagePositionPatient", 3, path)
    img = _pixels(ds, path)
    if img.ndim == 3 and _int_tag(ds, "NumberOfFrames", path, 1) > 1:
        raise InputError(
            f"{path}: multi-frame image without PerFrameFunctionalGroupsSequence; "
            "its slice positions are unknown"
        )
    th = _float(ds, "SliceThickness", path, required=False)
    return [(ipp, img)], geo, th


def _enhanced_frames(ds, path):
    shared = ds.get("SharedFunctionalGroupsSequence", [None])[0]
    per = ds.PerFrameFunctionalGroupsSequence
    pix = _pixels(ds, path)
    if pix.ndim == 2:
        pix = pix[None]
    if len(per) != pix.shape[0]:
        raise InputError(f"{path}: {len(per)} per-frame groups for {pix.shape[0]} frames")

    def item(group, seq):
        for g in (group, shared):
            if g is not None and seq in g:
                return g[seq][0]
        raise InputError(f"{path}: tag {seq} missing from the functional groups")

    frames = []
    geo = None
    th = None
    for i, group in enumerate(per):
        orient = item(group, "PlaneOrientationSequence")
        measures = item(group, "PixelMeasuresSequence")
        position = item(group, "PlanePositionSequence")
        g = _plane_geometry(orient, path, ds, measures=measures)
        if geo is None:
            geo = g
        else:
            _check_same_geometry((geo, path), g, f"{path} frame {i + 1}")
        th = th if th is not None else _float(measures, "SliceThickness", path, required=False)
        frames.append((_vector(position, "ImagePositionPatient", 3, path), _rescale(pix[i], group, shared, ds)))
    return frames, geo, th


def _plane_geometry(orient_src, path, ds, measures=None):
    iop = _vector(orient_src, "ImageOrientationPatient", 6, path)
    row_dir, col_dir = iop[:3], iop[3:]
    for name, v in (("row", row_dir), ("column", col_dir)):
        n = np.linalg.norm(v)
        if not np.isfinite(n) or abs(n - 1.0) > 0.01:
            raise InputError(
                f"{path}: ImageOrientationPatient (0020,0037) {name} direction has length {n:.4g}, not 1"
            )
    row_dir = row_dir / np.linalg.norm(row_dir)
    col_dir = col_dir / np.linalg.norm(col_dir)
    if abs(row_dir @ col_dir) > 0.01:
        raise InputError(f"{path}: ImageOrientationPatient (0020,0037) row and column directions are not perpendicular")
    spacing = _vector(measures if measures is not None else ds, "PixelSpacing", 2, path)
    if not np.all(spacing > 0):
        raise InputError(f"{path}: PixelSpacing (0028,0030) must be positive, got {spacing.tolist()}")
    rows, cols = _int_tag(ds, "Rows", path, 0), _int_tag(ds, "Columns", path, 0)
    if rows <= 0 or cols <= 0:
        raise InputError(f"{path}: Rows/Columns (0028,0010/0011) missing or zero")
    return row_dir, col_dir, (float(spacing[0]), float(spacing[1])), (rows, cols)


def _check_same_geometry(first, geo, where):
    (row0, col0, sp0, shape0), f0 = first
    row, col, sp, shape = geo
    if np.abs(row - row0).max() > _DIR_TOL or np.abs(col - col0).max() > _DIR_TOL:
        raise InputError(
            f"{where}: ImageOrientationPatient differs from {Path(str(f0)).name} (slices are not "
            "parallel); export one series of parallel slices, or pick one with --series"
        )
    if abs(sp[0] - sp0[0]) > 1e-4 or abs(sp[1] - sp0[1]) > 1e-4:
        raise InputError(f"{where}: PixelSpacing {list(sp)} differs from {Path(str(f0)).name} ({list(sp0)})")
    if shape != shape0:
        raise InputError(f"{where}: matrix {shape[0]}x{shape[1]} differs from {Path(str(f0)).name} ({shape0[0]}x{shape0[1]})")


class _UnreadablePixels(InputError):
    """Pixel data that cannot be decoded although its syntax is supported (truncated or
    corrupt file); a folder loader skips such a file with a warning."""

    def __init__(self, message: str, reason: str):
        super().__init__(message)
        self.reason = reason


def _pixels(ds, path) -> np.ndarray:
    ts = str(getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", "") or "")
    if "PixelData" not in ds and "FloatPixelData" not in ds:
        raise _UnreadablePixels(f"{path}: no pixel data (7FE0,0010)", "no pixel data (7FE0,0010); truncated?")
    try:
        arr = ds.pixel_array
    except Exception as exc:
        msg = _short(exc)
        hint = _DECODER_HINTS.get(ts)
        if hint:
            raise InputError(
                f"{path}: pixel data uses compressed transfer syntax {ts} that this installation "
                f"cannot decode ({msg}); install the plugin: pip install {hint}"
            ) from None
        raise _UnreadablePixels(f"{path}: cannot decode pixel data ({msg})", msg) from None
    arr = np.asarray(arr)
    spp = _int_tag(ds, "SamplesPerPixel", path, 1)
    if spp == 3 or (arr.ndim >= 3 and arr.shape[-1] == 3 and spp != 1):
        log.warning("%s: colour image converted to grey (mean of channels)", path)
        arr = arr.astype(np.float32).mean(axis=-1)
    if "PerFrameFunctionalGroupsSequence" in ds:
        return arr.astype(np.float32)  # rescaled per frame by the caller
    return _rescale(arr, ds, None, ds)


def _rescale(arr, group, shared, ds) -> np.ndarray:
    slope, intercept = 1.0, 0.0
    src = None
    for g in (group, shared):
        if g is not None and "PixelValueTransformationSequence" in g:
            src = g.PixelValueTransformationSequence[0]
            break
    src = src if src is not None else ds
    where = getattr(ds, "filename", "?")
    slope = _float(src, "RescaleSlope", where, required=False)
    intercept = _float(src, "RescaleIntercept", where, required=False)
    slope = 1.0 if slope is None else slope
    intercept = 0.0 if intercept is None else intercept
    if not np.isfinite(slope) or slope == 0:
        raise InputError(f"{getattr(ds, 'filename', '?')}: RescaleSlope (0028,1053) is {slope}; cannot rescale")
    return np.asarray(arr, np.float32) * np.float32(slope) + np.float32(intercept)


def _vector(ds, keyword, n, path) -> np.ndarray:
    if ds is None or keyword not in ds or ds.get(keyword) is None or ds.get(keyword) == "":
        raise InputError(f"{path}: required tag {keyword} is missing; cannot place the image in space")
    try:
        v = np.array([float(x) for x in ds.get(keyword)], float)
    except (TypeError, ValueError):
        raise InputError(f"{path}: tag {keyword} has a non-numeric value {ds.get(keyword)!r}") from None
    if v.shape != (n,) or not np.isfinite(v).all():
        raise InputError(f"{path}: tag {keyword} must hold {n} finite numbers, got {ds.get(keyword)!r}")
    return v


def _int_tag(ds, keyword, path, default: int) -> int:
    """An integer tag (``default`` when absent or empty); InputError naming it when garbage."""
    value = ds.get(keyword, None)
    if value is None or value == "":
        return default
    try:
        return int(value)
    except (TypeError, ValueError):
        raise InputError(f"{path}: tag {keyword} is not an integer: {value!r}") from None


def _frames_count(ds) -> int:
    """NumberOfFrames for the series listing; 1 when absent or unreadable (checked on load)."""
    try:
        return max(1, int(ds.get("NumberOfFrames", 1) or 1))
    except (TypeError, ValueError):
        return 1


def _float(ds, keyword, path, required=True):
    if keyword not in ds or ds.get(keyword) in (None, ""):
        if required:
            raise InputError(f"{path}: required tag {keyword} is missing")
        return None
    try:
        v = float(ds.get(keyword))
    except (TypeError, ValueError):
        raise InputError(f"{path}: tag {keyword} is not a number: {ds.get(keyword)!r}") from None
    if not np.isfinite(v):
        raise InputError(f"{path}: tag {keyword} is not finite")
    return v


def _spacing_warnings(positions, source) -> list[str]:
    if len(positions) < 3:
        return []
    steps = np.diff(positions)
    med = float(np.median(steps))
    out = []
    gaps = np.nonzero(steps > 1.5 * med)[0]
    for g in gaps:
        out.append(
            f"{source}: gap of {steps[g]:.3g} mm between slices {g} and {g + 1} (usual spacing "
            f"{med:.3g} mm): a slice may be missing; true positions are used"
        )
    if not len(gaps) and np.abs(steps - med).max() > 0.01 * med + 1e-3:
        out.append(
            f"{source}: uneven slice spacing ({steps.min():.3g} to {steps.max():.3g} mm); true positions are used"
        )
    return out


def _clean_nans(voxels, source):
    bad = ~np.isfinite(voxels)
    if not bad.any():
        return voxels, []
    voxels = voxels.copy()
    voxels[bad] = 0.0
    return voxels, [f"{source}: {int(bad.sum())} NaN/infinite voxel value(s) set to 0"]


def _with_warnings(vol: Volume, extra: list[str]) -> Volume:
    if not extra:
        return vol
    return Volume(
        vol.voxels, vol.origins_lps, vol.row_dir, vol.col_dir, vol.pixel_spacing_mm,
        vol.slice_thickness_mm, vol.source, vol.meta, tuple(extra) + tuple(vol.warnings),
    )


def _volume_from_ijk_affine(data_ijk, affine_lps, source, thickness=None, meta=None) -> Volume:
    """Build a Volume from an array indexed ``[i, j, k]`` and its 4x4 (i, j, k) -> LPS affine.

    Array axis 0 becomes the column index, axis 1 the row index, axis 2 the slice index
    (the NIfTI / NRRD / ITK convention). A shear between the slice axis and the image
    plane is kept exactly through per-slice origins; an in-plane shear is refused.
    """
    data = np.asarray(data_ijk)
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim == 2:
        data = data[..., None]
    if data.ndim != 3:
        raise InputError(f"{source}: expected a 3D image, got shape {data.shape}")
    a = np.asarray(affine_lps, float)
    if not np.isfinite(a).all():
        raise InputError(f"{source}: the voxel-to-world affine contains NaN")
    ci, cj, ck = a[:3, 0], a[:3, 1], a[:3, 2]
    si, sj = np.linalg.norm(ci), np.linalg.norm(cj)
    if si <= 0 or sj <= 0 or np.linalg.norm(ck) <= 0:
        raise InputError(f"{source}: the voxel-to-world affine has a zero-length axis")
    row_dir, col_dir = ci / si, cj / sj
    if abs(row_dir @ col_dir) > 1e-3:
        raise InputError(
            f"{source}: image axes i and j are not perpendicular (in-plane shear, cos = "
            f"{row_dir @ col_dir:.4f}); resample the image to an orthogonal grid first"
        )
    normal = np.cross(row_dir, col_dir)
    step = ck @ normal
    if abs(step) < 1e-6:
        raise InputError(f"{source}: the slice axis lies in the image plane; not a stack of slices")
    warnings = []
    if np.linalg.norm(ck - step * normal) > 1e-3 * abs(step):
        warnings.append(f"{source}: slice axis is sheared relative to the image plane; slice origins used as given")
    n = data.shape[2]
    origins = np.array([a[:3, 3] + k * ck for k in range(n)])
    voxels = np.ascontiguousarray(np.transpose(data, (2, 1, 0))).astype(np.float32)
    if step < 0:  # flipped slice axis: store slices in increasing position along the normal
        voxels = voxels[::-1].copy()
        origins = origins[::-1].copy()
    voxels, nan_warning = _clean_nans(voxels, source)
    warnings.extend(nan_warning)
    return Volume(
        voxels, origins, row_dir, col_dir, (float(sj), float(si)),
        float(thickness) if thickness else abs(float(step)), source, meta or {}, tuple(warnings),
    )


def _load_nifti(path: Path) -> Volume:
    import nibabel as nib

    try:
        img = nib.load(str(path))
        data = np.asanyarray(img.dataobj, dtype=np.float32)  # applies scl_slope / scl_inter
    except Exception as exc:
        raise InputError(f"{path}: not a readable NIfTI file ({_short(exc)})") from None
    ras = img.affine
    lps = np.diag([-1.0, -1.0, 1.0, 1.0]) @ ras  # NIfTI world is RAS
    return _volume_from_ijk_affine(data, lps, str(path), meta={"format": "nifti"})


_NRRD_SPACES = {
    "left-posterior-superior": np.array([1.0, 1.0, 1.0]),
    "lps": np.array([1.0, 1.0, 1.0]),
    "right-anterior-superior": np.array([-1.0, -1.0, 1.0]),
    "ras": np.array([-1.0, -1.0, 1.0]),
    "left-anterior-superior": np.array([1.0, -1.0, 1.0]),
    "las": np.array([1.0, -1.0, 1.0]),
}


def _load_nrrd(path: Path) -> Volume:
    import nrrd

    try:
        data, header = nrrd.read(str(path), index_order="F")
    except Exception as exc:
        raise InputError(f"{path}: not a readable NRRD file ({_short(exc)})") from None
    space = str(header.get("space", "")).lower()
    if space not in _NRRD_SPACES:
        raise InputError(
            f"{path}: NRRD 'space' field is {space or 'missing'!r}; zframe needs a patient space "
            "(left-posterior-superior or right-anterior-superior) to place the image"
        )
    dirs = header.get("space directions")
    origin = header.get("space origin")
    if dirs is None or origin is None:
        raise InputError(f"{path}: NRRD header lacks 'space directions' or 'space origin'")
    dirs = np.array([d if d is not None else [np.nan] * 3 for d in dirs], float)
    if dirs.shape[0] != data.ndim:
        # A non-spatial (e.g. channel) axis has no direction; zframe takes grey images only.
        raise InputError(f"{path}: NRRD has {data.ndim} axes but {dirs.shape[0]} space directions")
    flip = _NRRD_SPACES[space]
    a = np.eye(4)
    a[:3, :3] = (dirs * flip).T  # columns are the axis directions, in LPS
    a[:3, 3] = np.asarray(origin, float) * flip
    thick = None
    if "thicknesses" in header:
        try:
            t = [float(x) for x in header["thicknesses"]]
            thick = t[2] if len(t) > 2 and np.isfinite(t[2]) else None
        except (TypeError, ValueError):
            thick = None
    return _volume_from_ijk_affine(data.astype(np.float32), a, str(path), thickness=thick, meta={"format": "nrrd"})


def _short(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return (text[0] if text else type(exc).__name__)[:200]


def _name_list(paths, limit=5) -> str:
    names = [Path(p).name for p in paths]
    more = f", ... {len(names) - limit} more" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


# ============================================================================ writing


def format_ds(x: float) -> str:
    """Format a float as a DICOM Decimal String of at most 16 characters.

    >>> format_ds(0.1 + 0.2), format_ds(-123456.7890123456), format_ds(1.0e-12)
    ('0.3', '-123456.789012', '1e-12')
    """
    x = float(x)
    if not np.isfinite(x):
        raise ValueError(f"cannot write {x} as a DICOM DS value")
    for digits in range(12, 0, -1):
        s = f"{x:.{digits}g}"
        if len(s) <= 16:
            return s
    raise ValueError(f"cannot fit {x} in 16 characters")  # pragma: no cover


def _ds_list(values) -> list[str]:
    return [format_ds(v) for v in values]


def write_dicom_series(
    volume: Volume,
    out_dir: str | os.PathLike,
    *,
    series_description: str = "zframe phantom",
    patient_name: str = "ZFRAME^PHANTOM",
    patient_id: str = "ZFRAME0001",
    study_uid: str | None = None,
    series_uid: str | None = None,
    frame_of_reference_uid: str | None = None,
    uid_seed: int | None = None,
    series_number: int = 1,
) -> list[Path]:
    """Write a Volume as one MR Image Storage file per slice (``IM0001.dcm`` ...).

    Voxels are stored as unsigned 16-bit with RescaleSlope/Intercept chosen to keep
    the full float range (``value = stored * slope + intercept``). Geometry tags are
    written from the Volume exactly; DS values fit the 16-character limit. With
    ``uid_seed`` the UIDs are derived deterministically, so the same input gives the
    same files. ``out_dir`` is created if missing; existing files are never replaced.
    """
    import pydicom
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    def uid(tag: str, given: str | None) -> str:
        if given:
            return given
        if uid_seed is None:
            return generate_uid()
        return generate_uid(entropy_srcs=[f"zframe:{uid_seed}:{tag}"])

    study_uid = uid("study", study_uid)
    series_uid = uid("series", series_uid)
    for_uid = uid("for", frame_of_reference_uid)
    vox = np.asarray(volume.voxels, np.float64)
    lo, hi = float(np.nanmin(vox)), float(np.nanmax(vox))
    intercept = min(lo, 0.0)
    slope = (hi - intercept) / 65000.0 if hi > intercept else 1.0
    stored = np.clip(np.rint((vox - intercept) / slope), 0, 65535).astype(np.uint16)
    positions = volume.slice_positions_mm
    spacing = volume.slice_spacing_mm
    now = _dt.datetime(2000, 1, 1) if uid_seed is not None else _dt.datetime.now()
    paths = []
    for k in range(volume.n_slices):
        target = out / f"IM{k + 1:04d}.dcm"
        if target.exists():
            raise InputError(f"{target}: already exists; write into an empty folder")
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = _MR_IMAGE_STORAGE
        meta.MediaStorageSOPInstanceUID = uid(f"sop{k}", None)
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds = Dataset()
        ds.file_meta = meta
        ds.SOPClassUID = _MR_IMAGE_STORAGE
        ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
        ds.Modality = "MR"
        ds.PatientName = patient_name
        ds.PatientID = patient_id
        ds.PatientBirthDate = ""
        ds.PatientSex = "O"
        ds.StudyInstanceUID = study_uid
        ds.SeriesInstanceUID = series_uid
        ds.FrameOfReferenceUID = for_uid
        ds.PositionReferenceIndicator = ""
        ds.StudyDate = ds.SeriesDate = ds.ContentDate = now.strftime("%Y%m%d")
        ds.StudyTime = ds.SeriesTime = ds.ContentTime = now.strftime("%H%M%S")
        ds.StudyID = "1"
        ds.AccessionNumber = ""
        ds.ReferringPhysicianName = ""
        ds.Manufacturer = "zframe"
        ds.SeriesDescription = series_description
        ds.SeriesNumber = series_number
        ds.InstanceNumber = k + 1
        ds.ImageType = ["DERIVED", "SECONDARY"]
        ds.ScanningSequence = "SE"
        ds.SequenceVariant = "NONE"
        ds.ScanOptions = ""
        ds.MRAcquisitionType = "2D"
        ds.EchoTime = "100"
        ds.RepetitionTime = "3000"
        ds.EchoTrainLength = 1
        ds.MagneticFieldStrength = "3"
        ds.ImagePositionPatient = _ds_list(volume.origins_lps[k])
        ds.ImageOrientationPatient = _ds_list(np.concatenate([volume.row_dir, volume.col_dir]))
        ds.PixelSpacing = _ds_list(volume.pixel_spacing_mm)
        ds.SliceThickness = format_ds(volume.slice_thickness_mm)
        if spacing is not None:
            ds.SpacingBetweenSlices = format_ds(spacing)
        ds.SliceLocation = format_ds(positions[k])
        ds.SamplesPerPixel = 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.Rows, ds.Columns = int(vox.shape[1]), int(vox.shape[2])
        ds.BitsAllocated = 16
        ds.BitsStored = 16
        ds.HighBit = 15
        ds.PixelRepresentation = 0
        ds.RescaleSlope = format_ds(slope)
        ds.RescaleIntercept = format_ds(intercept)
        ds.RescaleType = "US"
        ds.PixelData = stored[k].tobytes()
        pydicom.dcmwrite(target, ds, enforce_file_format=True)
        paths.append(target)
    return paths


def write_nifti(volume: Volume, path: str | os.PathLike) -> Path:
    """Write a Volume with evenly spaced slices as NIfTI-1 (world = RAS, as NIfTI defines)."""
    import nibabel as nib

    path = Path(path)
    a = volume.affine_kji_to_lps  # raises for uneven spacing
    ijk_to_lps = np.eye(4)
    ijk_to_lps[:3, 0] = a[:3, 2]  # i = column
    ijk_to_lps[:3, 1] = a[:3, 1]  # j = row
    ijk_to_lps[:3, 2] = a[:3, 0]  # k = slice
    ijk_to_lps[:3, 3] = a[:3, 3]
    ras = np.diag([-1.0, -1.0, 1.0, 1.0]) @ ijk_to_lps
    data = np.ascontiguousarray(np.transpose(volume.voxels, (2, 1, 0))).astype(np.float32)
    img = nib.Nifti1Image(data, ras)
    img.set_qform(ras, code=1)
    img.set_sform(ras, code=1)
    nib.save(img, str(path))
    return path


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_output(path: str | os.PathLike, content: str | bytes, force: bool = False) -> Path:
    """Write a user-facing output file atomically.

    Refuses (``InputError``) when the folder does not exist, or when the file exists and
    ``force`` is false; nothing is written or changed then. Otherwise writes a temporary
    file in the same folder and renames it over the target.
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"{path}: folder {parent} does not exist; create it first")
    if path.exists() and not force:
        raise InputError(f"{path}: already exists; use --force to replace it")
    if path.is_dir():
        raise InputError(f"{path}: is a folder, not a file")
    data = content.encode("utf-8") if isinstance(content, str) else content
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent)
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path
