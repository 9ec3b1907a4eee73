"""Writing: DICOM series and NIfTI from a Volume; atomic output files that never replace
an existing file unless asked, nor an input."""

from __future__ import annotations

import datetime as _dt
import os
import tempfile
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..volume import Volume
from ._common import _as_path, printable
from .dicom import _MR_IMAGE_STORAGE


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
    file in the same folder and renames it over the target. Text is written as UTF-8;
    characters that cannot be (the bytes of a non-UTF-8 file name, see
    :func:`printable`) are written escaped, so writing never fails half-way.
    """
    path = _as_path(path)
    if not isinstance(content, (str, bytes, bytearray)):
        raise TypeError(f"content must be str or bytes, got {type(content).__name__}")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"{path}: folder {parent} does not exist; create it first")
    if path.exists() and not force:
        raise InputError(f"{path}: already exists; use --force to replace it")
    if path.is_dir():
        raise InputError(f"{path}: is a folder, not a file")
    data = printable(content).encode("utf-8") if isinstance(content, str) else bytes(content)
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
