"""DICOM: folders, classic and Enhanced MR files, series grouping, per-slice geometry."""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..volume import DIRECTION_TOLERANCE, Volume, direction_problem, position_problem, spacing_problem
from ._common import MAX_HEADER_BYTES, _IMAGE_SUFFIXES, _VoxelBudget, _as_path, _clean_nans, _inflated_size, _make_volume, _name_list, _short, _voxel_limit, _with_warnings

log = logging.getLogger("zframe.io")

_MR_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.4"
_ENHANCED_MR_STORAGE = "1.2.840.10008.5.1.4.1.1.4.1"
_DEFLATED = "1.2.840.10008.1.2.1.99"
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


class _NotDicom(InputError):
    """A file without the DICOM preamble ('DICM' at byte 128)."""


def _dcmread(path: Path, limit_bytes: int, stop_before_pixels: bool = False):
    """``pydicom.dcmread`` with a bounded look at deflated files first.

    pydicom inflates a deflated dataset (transfer syntax 1.2.840.10008.1.2.1.99) whole,
    even for ``stop_before_pixels``; a few kilobytes could inflate to gigabytes. Its
    inflated size is measured in chunks (nothing kept) and refused above
    ``limit_bytes`` + :data:`MAX_HEADER_BYTES` before pydicom sees the file. Raises
    :class:`_NotDicom` for a file without the DICM preamble.
    """
    import pydicom
    from pydicom.errors import InvalidDicomError
    from pydicom.filereader import read_preamble

    with open(path, "rb") as fp:
        if fp.read(132)[128:132] != b"DICM":  # cheap: a folder of many small files costs little
            raise _NotDicom(f"{path}: not a DICOM file (no 'DICM' preamble)")
        fp.seek(0)
        try:
            read_preamble(fp, False)
        except InvalidDicomError:
            raise _NotDicom(f"{path}: not a DICOM file (no 'DICM' preamble)") from None
        try:
            from pydicom.filereader import _read_file_meta_info

            meta = _read_file_meta_info(fp)
        except ImportError:  # pragma: no cover - other pydicom versions
            meta = None
        except Exception:  # a broken meta group: pydicom's own read says what is wrong
            meta = None
        ts = str(getattr(meta, "TransferSyntaxUID", "") or "") if meta is not None else ""
        if ts == _DEFLATED:
            _inflated_size(fp, "deflate", limit_bytes + MAX_HEADER_BYTES, path, "the deflated dataset")
    # Values longer than MAX_HEADER_BYTES (a huge private element, say) stay on disk until
    # read: a header's size does not become memory (a 300 MB private OB took 700 MB).
    return pydicom.dcmread(path, stop_before_pixels=stop_before_pixels, defer_size=MAX_HEADER_BYTES)


def _scan_folder(folder: Path, budget: _VoxelBudget | None = None) -> _Scan:
    budget = budget or _VoxelBudget(_voxel_limit(None))
    scan = _Scan()
    files = _files_below(folder)
    for f in files:
        try:
            ds = _dcmread(f, budget.max_bytes, stop_before_pixels=True)
        except _NotDicom:
            scan.non_dicom.append(f)
            continue
        except InputError as exc:  # a deflate bomb: the file is unusable, say why
            scan.corrupt.append((f, _short(exc).replace(f"{f}: ", "", 1)))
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


def _files_below(folder: Path) -> list[Path]:
    """Regular files below ``folder`` (recursive, symlinked folders not followed), sorted
    by path; plain strings while walking, so a folder of many files stays cheap."""
    out = []
    for root, _dirs, names in os.walk(folder):
        for name in names:
            full = os.path.join(root, name)
            if os.path.isfile(full):
                out.append(full)
    return [Path(f) for f in sorted(out)]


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
    folder = _as_path(folder)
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


def _load_dicom_folder(folder: Path, series: str | None, budget: _VoxelBudget) -> Volume:
    scan = _scan_folder(folder, budget)
    images = [f for f in scan.non_dicom if f.name.lower().endswith(_IMAGE_SUFFIXES)]
    notes = []
    if scan.non_dicom:
        seen = f" (including {_name_list(images)}: pass an image file directly to use it)" if images else ""
        notes.append(f"ignored {len(scan.non_dicom)} non-DICOM file(s){seen}")
    if not scan.series:
        if images and not scan.corrupt:
            raise InputError(
                f"{folder}: no DICOM images, but {len(images)} other image file(s): {_name_list(images)}; "
                f"pass one directly, e.g. zframe localize {images[0]}"
            )
        what = []
        if scan.non_dicom:
            what.append(f"{len(scan.non_dicom)} non-DICOM file(s)"
                        + (f" ({_name_list(images)}: pass an image file directly)" if images else ""))
        if scan.corrupt:
            what.append(f"{len(scan.corrupt)} unreadable DICOM file(s) ({_name_list(p for p, _ in scan.corrupt)})")
        if scan.no_pixels:
            what.append(f"{scan.no_pixels} DICOM file(s) without images")
        found = ", ".join(what) if what else "no files at all"
        reason = ""
        if len(scan.corrupt) == 1:
            reason = f"; {scan.corrupt[0][0].name}: {scan.corrupt[0][1]}"
        raise InputError(f"{folder}: no DICOM images found ({found}){reason}; point zframe at the series folder")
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
    vol = _load_dicom_files(list(info.files), source=str(folder), series=None,
                            headers=dict(scan.series[info.uid]), budget=budget)
    return _with_warnings(vol, warnings)


def _pixel_claim(ds, path) -> tuple[int, int, str]:
    """(voxels, bytes, description) the header says the pixel data holds."""
    rows, cols = _int_tag(ds, "Rows", path, 0), _int_tag(ds, "Columns", path, 0)
    if rows <= 0 or cols <= 0:
        raise InputError(f"{path}: Rows/Columns (0028,0010/0011) missing or zero")
    frames = max(_int_tag(ds, "NumberOfFrames", path, 1), 1)
    spp = max(_int_tag(ds, "SamplesPerPixel", path, 1), 1)
    bits = _int_tag(ds, "BitsAllocated", path, 16)
    voxels = rows * cols * frames
    n_bytes = voxels * spp * max(-(-bits // 8), 1)
    what = f"Rows x Columns x NumberOfFrames = {rows} x {cols} x {frames}" if frames > 1 else \
        f"Rows x Columns = {rows} x {cols}"
    return voxels, n_bytes, what


def _load_dicom_files(files, source, series=None, headers=None, budget=None) -> Volume:
    budget = budget or _VoxelBudget(_voxel_limit(None))
    headers = dict(headers or {})
    # 1. What the headers claim, for every file, before any pixel is read.
    readable = []
    warnings: list[str] = []
    total, sizes = 0, set()
    for f in files:
        ds = headers.get(f)
        if ds is None:
            try:
                ds = _dcmread(f, budget.max_bytes, stop_before_pixels=True)
            except _NotDicom:
                if len(files) == 1:
                    raise InputError(
                        f"{f}: not a DICOM file (no 'DICM' preamble); zframe reads DICOM files and folders, "
                        "NIfTI (.nii, .nii.gz, .hdr/.img) and NRRD (.nrrd, .nhdr)"
                    ) from None
                warnings.append(f"skipped non-DICOM file {f}")
                continue
            except Exception as exc:
                if len(files) == 1:
                    if isinstance(exc, InputError):
                        raise
                    raise InputError(f"{f}: not a readable DICOM file ({_short(exc)})") from None
                warnings.append(f"skipped unreadable DICOM file {f} ({_short(exc)})")
                continue
        if series is not None and str(ds.get("SeriesInstanceUID", "")) != series:
            raise InputError(f"{f}: SeriesInstanceUID is {ds.get('SeriesInstanceUID')}, not {series}")
        if "Rows" not in ds:
            if len(files) == 1:
                raise InputError(f"{f}: a DICOM file without an image (no Rows (0028,0010))")
            warnings.append(f"skipped DICOM file {f} (no image)")
            continue
        voxels, n_bytes, what = _pixel_claim(ds, f)
        if len(files) == 1:
            budget.claim(voxels, f, f"its header ({what})")
        if n_bytes > budget.limit * 8:
            raise InputError(f"{f}: the header claims {n_bytes:,} bytes of pixel data ({what}); refused before "
                             "reading it")
        total += voxels
        sizes.add(what.split(" = ")[-1])
        readable.append(f)
    if len(files) > 1:
        each = f"{', '.join(sorted(sizes)[:3])}{', ...' if len(sizes) > 3 else ''}"
        budget.claim(total, source, f"the series ({len(readable)} files of {each})")
    # 2. The pixels.
    slices = []  # (origin, image2d, path, frame index)
    geometry = None
    thickness = None
    meta: dict = {}
    for f in readable:
        try:
            ds = _dcmread(f, budget.limit * 8)
        except Exception as exc:
            if len(files) == 1:
                raise InputError(f"{f}: not a readable DICOM file ({_short(exc)})") from None
            warnings.append(f"skipped unreadable DICOM file {f} ({_short(exc)})")
            continue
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
            _check_same_frame_of_reference(meta, ds, f, geometry[1])
        thickness = thickness if thickness is not None else th
        slices.extend((origin, img, f, idx) for idx, (origin, img) in enumerate(frames))
        del ds
    if not slices:
        raise InputError(f"{source}: no readable DICOM image in {len(files)} file(s)")
    (row_dir, col_dir, spacing, _shape), _ = geometry
    normal = np.cross(row_dir, col_dir)
    normal /= np.linalg.norm(normal)
    positions = np.array([s[0] @ normal for s in slices])
    order = np.argsort(positions, kind="stable")
    slices = [slices[i] for i in order]
    positions = positions[order]
    # Duplicates: same plane twice (e.g. a re-export next to the original). The same
    # plane holding a different image is not a duplicate: the positions cannot be trusted.
    keep = [0]
    for i in range(1, len(slices)):
        if abs(positions[i] - positions[keep[-1]]) < _POS_TOL_MM:
            first = slices[keep[-1]]
            if not _same_image(first[1], slices[i][1]):
                raise InputError(
                    f"{slices[i][2]}{_frame_name(slices[i])}: at the same position as {first[2].name}"
                    f"{_frame_name(first)} "
                    f"({positions[i]:.3f} mm along the slice normal) but holds a different image: the series "
                    "holds repeated acquisitions (dynamics, echoes, averages) or made-up positions; export "
                    "one image per position"
                )
            warnings.append(
                f"duplicate slice at {positions[i]:.3f} mm along the normal: kept "
                f"{first[2].name}, ignored {slices[i][2].name}"
            )
        else:
            keep.append(i)
    slices = [slices[i] for i in keep]
    positions = positions[keep]
    warnings.extend(_spacing_warnings(positions, source))
    warnings.extend(_modality_warning(meta.get("Modality", ""), source))
    voxels = np.empty((len(slices),) + slices[0][1].shape, np.float32)
    for k, s in enumerate(slices):
        voxels[k] = s[1]
    origins = np.array([s[0] for s in slices])
    meta["files"] = [str(s[2]) for s in slices]
    del slices
    voxels, nan_warning = _clean_nans(voxels, source)
    warnings.extend(nan_warning)
    if thickness is None:
        thickness = float(np.median(np.diff(positions))) if len(positions) > 1 else 1.0
        warnings.append(f"{source}: no SliceThickness; assuming {thickness:.3g} mm")
        if spacing_problem(thickness) is not None:
            raise InputError(f"{source}: no SliceThickness, and the slice spacing {spacing_problem(thickness)}")
    return _make_volume(voxels, origins, row_dir, col_dir, spacing, thickness, source, meta, tuple(warnings))


def _modality_warning(modality: str, source) -> list[str]:
    """A warning when a series is not MR: its geometry is used as stated (DICOM defines it
    the same for every modality), but the checks' physics is MR's.

    Warned, not refused: the pose depends only on the geometry and on where the tubes
    show, and every check of the verdict (residuals, section shapes, symmetries, motion)
    is made on the image itself, so a scan in which the tubes look unlike MR fails those
    checks rather than passing silently; what is MR-specific is what the limits and the
    uncertainty assume (bright fluid, an MR blur and slice profile, the distortion term of
    the residual limit), which the user should know is assumed. An absent Modality (an
    over-anonymised export) is not warned: DICOM requires it, but its absence says
    nothing about the physics.
    """
    m = str(modality or "").strip().upper()
    if not m or m == "MR":
        return []
    return [f"{source}: Modality (0008,0060) is {m!r}, not MR: zframe assumes MR tube physics (bright fluid, "
            "an MR section shape and slice profile, the residual limit's distortion term); the pose uses the "
            "stated geometry, but check the QA report before trusting it"]


def _frame_name(s) -> str:
    """" frame N" for a frame of a multi-frame file, else ""."""
    return f" frame {s[3] + 1}" if s[3] else ""


def _same_image(a: np.ndarray, b: np.ndarray) -> bool:
    """True when two slices hold the same image (up to rescaling round-off)."""
    if a.shape != b.shape:
        return False
    scale = max(float(np.nanmax(np.abs(a))) if a.size else 0.0, 1e-12)
    with np.errstate(invalid="ignore"):
        diff = np.nanmax(np.abs(a.astype(np.float64) - b))
    return bool(diff <= 1e-3 * scale) if np.isfinite(diff) else bool(np.array_equal(a, b, equal_nan=True))



def _classic_frame(ds, path):
    geo = _plane_geometry(ds, path, ds)
    ipp = _position(ds, path)
    if _int_tag(ds, "NumberOfFrames", path, 1) > 1:
        raise InputError(
            f"{path}: multi-frame image without PerFrameFunctionalGroupsSequence; "
            "its slice positions are unknown"
        )
    th = _slice_thickness(ds, path)
    img = _pixels(ds, path)
    if img.ndim != 2:
        raise InputError(f"{path}: pixel data of shape {img.shape} is not one 2D image")
    return [(ipp, img)], geo, th


def _slice_thickness(src, path, where=None):
    """SliceThickness (mm) checked for plausibility, or None when absent; also checks
    SpacingBetweenSlices when present (neither is allowed to be absurd)."""
    th = _float(src, "SliceThickness", path, required=False)
    if th is not None:
        problem = spacing_problem(th)
        if problem is not None:
            raise InputError(f"{path}{where or ''}: SliceThickness (0018,0050) {problem}; the header is broken")
    sbs = _float(src, "SpacingBetweenSlices", path, required=False)
    if sbs is not None:
        problem = spacing_problem(abs(sbs))
        if problem is not None:
            raise InputError(f"{path}{where or ''}: SpacingBetweenSlices (0018,0088) {problem}; the header is broken")
    return th


def _enhanced_frames(ds, path):
    shared_seq = ds.get("SharedFunctionalGroupsSequence", None)
    shared = shared_seq[0] if shared_seq else None
    per = ds.PerFrameFunctionalGroupsSequence
    n_frames = _int_tag(ds, "NumberOfFrames", path, 1)
    if len(per) != n_frames:
        raise InputError(f"{path}: {len(per)} per-frame functional groups for NumberOfFrames {n_frames}")

    def item(group, seq):
        for g in (group, shared):
            if g is not None and seq in g and len(g[seq].value):
                return g[seq][0]
        raise InputError(f"{path}: tag {seq} missing from the functional groups; cannot place the frames in space")

    frames = []
    geo = None
    th = None
    for i, group in enumerate(per):  # geometry of every frame before decoding any pixel
        orient = item(group, "PlaneOrientationSequence")
        measures = item(group, "PixelMeasuresSequence")
        position = item(group, "PlanePositionSequence")
        g = _plane_geometry(orient, path, ds, measures=measures)
        if geo is None:
            geo = g
        else:
            _check_same_geometry((geo, path), g, f"{path} frame {i + 1}")
        t = _slice_thickness(measures, path, f" frame {i + 1}")
        th = th if th is not None else t
        frames.append(_position(position, path))
    pix = _pixels(ds, path)
    if pix.ndim == 2:
        pix = pix[None]
    if pix.ndim != 3 or len(per) != pix.shape[0]:
        raise InputError(f"{path}: {len(per)} per-frame groups for pixel data of shape {pix.shape}")
    return [(ipp, _rescale(pix[i], per[i], shared, ds)) for i, ipp in enumerate(frames)], geo, th


def _plane_geometry(orient_src, path, ds, measures=None):
    iop = _vector(orient_src, "ImageOrientationPatient", 6, path)
    row_dir, col_dir = iop[:3], iop[3:]
    problem = direction_problem(row_dir, col_dir)
    if problem is not None:
        raise InputError(
            f"{path}: ImageOrientationPatient (0020,0037): {problem}; zframe needs unit, perpendicular "
            "image axes: re-export the series (or resample it to an orthogonal grid)"
        )
    row_dir = row_dir / np.linalg.norm(row_dir)
    col_dir = col_dir / np.linalg.norm(col_dir)
    spacing = _vector(measures if measures is not None else ds, "PixelSpacing", 2, path)
    for name, v in zip(("row", "column"), spacing):
        problem = spacing_problem(v)
        if problem is not None:
            raise InputError(f"{path}: PixelSpacing (0028,0030) {name} spacing {problem}; the header is broken")
    rows, cols = _int_tag(ds, "Rows", path, 0), _int_tag(ds, "Columns", path, 0)
    if rows <= 0 or cols <= 0:
        raise InputError(f"{path}: Rows/Columns (0028,0010/0011) missing or zero")
    return row_dir, col_dir, (float(spacing[0]), float(spacing[1])), (rows, cols)


def _check_same_geometry(first, geo, where):
    (row0, col0, sp0, shape0), f0 = first
    row, col, sp, shape = geo
    if np.abs(row - row0).max() > DIRECTION_TOLERANCE or np.abs(col - col0).max() > DIRECTION_TOLERANCE:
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
    if "PixelData" not in ds and "FloatPixelData" not in ds and "DoubleFloatPixelData" not in ds:
        raise _UnreadablePixels(f"{path}: no pixel data (7FE0,0010)", "no pixel data (7FE0,0010); truncated?")
    try:
        arr = ds.pixel_array
    except MemoryError:
        raise InputError(f"{path}: out of memory decoding the pixel data") from None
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
    if arr.dtype.kind not in "iuf":
        raise InputError(f"{path}: pixel data of type {arr.dtype} is not a grey-level image")
    spp = _int_tag(ds, "SamplesPerPixel", path, 1)
    if spp == 3 or (arr.ndim >= 3 and arr.shape[-1] == 3 and spp != 1):
        log.warning("%s: colour image converted to grey (mean of channels)", path)
        arr = arr.astype(np.float32).mean(axis=-1)
    if "PerFrameFunctionalGroupsSequence" in ds:
        return arr.astype(np.float32, copy=False)  # rescaled per frame by the caller
    return _rescale(arr, ds, None, ds)


def _rescale(arr, group, shared, ds) -> np.ndarray:
    slope, intercept = 1.0, 0.0
    src = None
    for g in (group, shared):
        if g is not None and "PixelValueTransformationSequence" in g and len(g.PixelValueTransformationSequence):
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
    out = np.asarray(arr, np.float32) * np.float32(slope)
    out += np.float32(intercept)
    return out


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


def _check_same_frame_of_reference(meta: dict, ds, path, first) -> None:
    """Positions of slices in different frames of reference are not in one space."""
    uid = str(ds.get("FrameOfReferenceUID", ""))
    if uid and meta.get("FrameOfReferenceUID") and uid != meta["FrameOfReferenceUID"]:
        raise InputError(
            f"{path}: FrameOfReferenceUID (0020,0052) {uid} differs from {Path(str(first)).name}'s "
            f"({meta['FrameOfReferenceUID']}): its patient coordinates are not those of the other slices "
            "(the patient or table was re-registered between them); export slices of one frame of reference"
        )


def _position(ds, path) -> np.ndarray:
    """ImagePositionPatient (0020,0032), LPS mm, checked for plausibility."""
    ipp = _vector(ds, "ImagePositionPatient", 3, path)
    problem = position_problem(ipp)
    if problem is not None:
        raise InputError(f"{path}: ImagePositionPatient (0020,0032) {ipp.tolist()} {problem}; the header is broken")
    return ipp


def _int_tag(ds, keyword, path, default: int) -> int:
    """An integer tag (``default`` when absent or empty); InputError naming it when garbage."""
    value = ds.get(keyword, None)
    if value is None or value == "":
        return default
    try:
        return int(value)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{path}: tag {keyword} is not an integer: {value!r}") from None


def _frames_count(ds) -> int:
    """NumberOfFrames for the series listing; 1 when absent or unreadable (checked on load)."""
    try:
        return max(1, int(ds.get("NumberOfFrames", 1) or 1))
    except (TypeError, ValueError, OverflowError):
        return 1


def _float(ds, keyword, path, required=True):
    if keyword not in ds or ds.get(keyword) in (None, ""):
        if required:
            raise InputError(f"{path}: required tag {keyword} is missing")
        return None
    try:
        v = float(ds.get(keyword))
    except (TypeError, ValueError, OverflowError):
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


