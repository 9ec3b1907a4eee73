"""NIfTI-1/-2 (and .hdr/.img pairs): patient geometry from the qform or sform, never invented."""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..volume import Volume
from ._common import MAX_HEADER_BYTES, _VoxelBudget, _prod, _short, _volume_from_ijk_affine


# NIfTI xform codes (nifti1.h): which world a qform / sform maps to.
_NIFTI_XFORM = {1: "scanner_anat", 2: "aligned_anat", 3: "talairach", 4: "mni_152", 5: "template_other"}
_NIFTI_UNITS_MM = {"mm": 1.0, "meter": 1000.0, "micron": 1e-3, "unknown": 1.0}


def _read_head(path: Path, n: int) -> bytes:
    """The first ``n`` bytes of a file, decompressed when it is gzip (bounded)."""
    import gzip

    with open(path, "rb") as fh:
        magic = fh.read(2)
    if magic == b"\x1f\x8b":
        with gzip.open(path, "rb") as fh:
            return fh.read(n)
    with open(path, "rb") as fh:
        return fh.read(n)


def _nifti_header(path: Path):
    """The NIfTI-1/-2 header parsed from the first bytes only (no extensions, no data)."""
    import io as _io

    import nibabel as nib

    try:
        raw = _read_head(path, 544)
    except (OSError, EOFError, zlib.error) as exc:
        raise InputError(f"{path}: not a readable NIfTI file ({_short(exc)})") from None
    if len(raw) < 348:
        raise InputError(f"{path}: not a readable NIfTI file ({len(raw)} bytes, shorter than a NIfTI header)")
    sizes = {int.from_bytes(raw[:4], "little"), int.from_bytes(raw[:4], "big")}
    if 540 in sizes and len(raw) >= 540:
        cls = nib.Nifti2Header
    elif 348 in sizes:
        cls = nib.Nifti1Header
    else:
        raise InputError(f"{path}: not a NIfTI file (header size field is not 348 or 540)")
    try:
        hdr = cls.from_fileobj(_io.BytesIO(raw[: cls.template_dtype.itemsize] + b"\0" * 4), check=False)
    except Exception as exc:
        raise InputError(f"{path}: not a readable NIfTI file ({_short(exc)})") from None
    magic = bytes(hdr["magic"]).rstrip(b"\0")
    if magic not in (b"n+1", b"ni1", b"n+2", b"ni2"):
        raise InputError(
            f"{path}: an ANALYZE 7.5 header (no NIfTI magic): it has no patient coordinates; convert the "
            "scan to NIfTI with its scanner geometry (e.g. dcm2niix), or pass the DICOM series"
        )
    return hdr, magic


def _load_nifti(path: Path, budget: _VoxelBudget) -> Volume:
    import nibabel as nib

    pair = path.suffix.lower() in (".hdr", ".img")
    hdr_path = path.with_suffix(".hdr") if path.suffix.lower() == ".img" else path
    if pair and not hdr_path.is_file():
        raise InputError(f"{path}: the NIfTI/ANALYZE header {hdr_path.name} is missing")
    hdr, magic = _nifti_header(hdr_path)
    if pair != (magic in (b"ni1", b"ni2")):
        kind = "a .hdr/.img pair" if magic in (b"ni1", b"ni2") else "a single-file NIfTI"
        raise InputError(f"{hdr_path}: the header says it is {kind}, which does not match the file name")
    header_size = 540 if magic in (b"n+2", b"ni2") else 348
    # 1. Sizes, before anything is allocated.
    dim = [int(d) for d in hdr["dim"]]
    ndim = dim[0]
    if not 1 <= ndim <= 7 or any(d < 1 for d in dim[1:ndim + 1]):
        raise InputError(f"{hdr_path}: NIfTI dim {dim} is not a valid image size")
    shape = dim[1:ndim + 1]
    if _prod(shape[3:]) != 1:
        raise InputError(
            f"{hdr_path}: holds {_prod(shape[3:])} volumes (shape {' x '.join(map(str, shape))}, e.g. a time "
            "series); zframe needs one 3D image: extract one volume first"
        )
    spatial = (shape + [1, 1])[:3]
    budget.claim(_prod(spatial), hdr_path, f"the NIfTI header (dim {' x '.join(map(str, spatial))})")
    try:
        dtype = hdr.get_data_dtype()
    except Exception as exc:
        raise InputError(f"{hdr_path}: NIfTI datatype {int(hdr['datatype'])} is unknown ({_short(exc)})") from None
    if dtype.kind not in "iuf" or dtype.fields is not None:
        raise InputError(f"{hdr_path}: NIfTI datatype {dtype} (code {int(hdr['datatype'])}) is not a grey-level "
                         "image")
    n_bytes = _prod(spatial) * dtype.itemsize
    try:
        vox_offset = int(float(hdr["vox_offset"]))
    except (TypeError, ValueError, OverflowError):
        vox_offset = -1
    lowest = 0 if pair else header_size
    if not lowest <= vox_offset <= header_size + MAX_HEADER_BYTES:
        raise InputError(f"{hdr_path}: NIfTI vox_offset {hdr['vox_offset']} is not between {lowest} and "
                         f"{header_size + MAX_HEADER_BYTES} bytes; the header is broken")
    _check_nifti_extensions(hdr_path, header_size, None if pair else vox_offset)
    data_path = hdr_path.with_suffix(".img") if pair else hdr_path
    if not data_path.is_file():
        raise InputError(f"{hdr_path}: the NIfTI data file {data_path.name} is missing")
    with open(data_path, "rb") as fh:
        compressed = fh.read(2) == b"\x1f\x8b"
    if not compressed and data_path.stat().st_size < vox_offset + n_bytes:
        raise InputError(
            f"{data_path}: the header claims {n_bytes:,} bytes of {dtype} data at offset {vox_offset} "
            f"(dim {' x '.join(map(str, spatial))}), but the file holds {data_path.stat().st_size:,} bytes: "
            "truncated, or the header is wrong"
        )
    # 2. Geometry: only coordinates the file states, never nibabel's pixdim fallback.
    affine_ras, warnings = _nifti_world(hdr_path, hdr)
    # 3. The data (nibabel reads exactly the claimed bytes, even from gzip).
    try:
        img = nib.load(str(hdr_path))
        data = np.asanyarray(img.dataobj, dtype=np.float32)  # applies scl_slope / scl_inter
    except MemoryError:
        raise InputError(f"{path}: out of memory reading the image data") from None
    except Exception as exc:
        raise InputError(f"{path}: not a readable NIfTI file ({_short(exc)})") from None
    del img
    lps = np.diag([-1.0, -1.0, 1.0, 1.0]) @ affine_ras  # NIfTI world is RAS
    return _volume_from_ijk_affine(data, lps, str(path), meta={"format": "nifti"}, warnings=warnings)


def _check_nifti_extensions(path: Path, header_size: int, vox_offset: int | None) -> None:
    """Walk the NIfTI extension chain in bounded reads: every extension must end before
    the data (``vox_offset``; for a .hdr file, its end) and within :data:`MAX_HEADER_BYTES`,
    so reading them (nibabel trusts each extension's size) cannot inflate a bomb."""
    limit = header_size + MAX_HEADER_BYTES if vox_offset is None else vox_offset
    raw = _read_head(path, limit + 1)
    if vox_offset is None and len(raw) > limit:
        raise InputError(f"{path}: the NIfTI header file holds more than {MAX_HEADER_BYTES:,} bytes of extensions")
    end = len(raw) if vox_offset is None else vox_offset
    flag = raw[header_size:header_size + 4]
    if len(flag) < 4 or flag[0] == 0:
        return
    little = int.from_bytes(raw[:4], "little") in (348, 540)
    pos = header_size + 4
    while pos + 8 <= end:
        esize = int.from_bytes(raw[pos:pos + 4], "little" if little else "big", signed=True)
        if esize < 8 or pos + esize > end:
            raise InputError(
                f"{path}: a NIfTI extension at byte {pos} claims {esize:,} bytes, running past the "
                f"{'data offset' if vox_offset is not None else 'end of the header'} ({end}); the header is broken"
            )
        pos += esize


def _nifti_world(path: Path, hdr) -> tuple[np.ndarray, list[str]]:
    """The voxel -> scanner RAS (mm) affine a NIfTI header states, and warnings.

    Uses the sform when its code says scanner coordinates, else the qform; refuses a
    header that states none (both codes 0: nibabel would invent an affine from pixdim)
    or only a template space (Talairach, MNI).
    """
    warnings: list[str] = []
    forms = []
    for name, getter in (("sform", hdr.get_sform), ("qform", hdr.get_qform)):
        code = int(hdr[f"{name}_code"])
        if code in _NIFTI_XFORM:
            try:
                affine = np.asarray(getter(), float)
            except Exception as exc:
                raise InputError(f"{path}: the NIfTI {name} cannot be read ({_short(exc)})") from None
            forms.append((name, code, affine))
    if not forms:
        codes = (int(hdr["qform_code"]), int(hdr["sform_code"]))
        which = "both 0" if codes == (0, 0) else f"{codes[0]} and {codes[1]}, neither a valid NIfTI space"
        raise InputError(
            f"{path}: no patient coordinates: qform_code and sform_code are {which}, so the image has no "
            "position in the scanner; zframe will not invent one from the voxel size. Convert the scan "
            "with its geometry (e.g. dcm2niix), or pass the DICOM series"
        )
    scanner = [f for f in forms if f[1] == 1]
    aligned = [f for f in forms if f[1] == 2]
    if scanner:
        name, code, affine = scanner[0]
        if len(scanner) == 2 and np.abs(scanner[0][2] - scanner[1][2]).max() > 1e-3:
            warnings.append(f"{path}: sform and qform differ (by up to "
                            f"{np.abs(scanner[0][2] - scanner[1][2]).max():.3g}); the sform is used")
    elif aligned:
        name, code, affine = aligned[0]
        warnings.append(f"{path}: the NIfTI {name} maps to 'aligned_anat' coordinates (code 2), not "
                        "explicitly the scanner's; the pose is in that space")
    else:
        spaces = ", ".join(f"{n} {_NIFTI_XFORM[c]} (code {c})" for n, c, _ in forms)
        raise InputError(
            f"{path}: the image is in a template space ({spaces}), not the scanner's patient coordinates; "
            "a robot pose needs the scan as acquired: pass the original (DICOM) series"
        )
    if not np.isfinite(affine).all():
        raise InputError(f"{path}: the NIfTI {name} holds NaN or infinite values")
    try:
        unit = hdr.get_xyzt_units()[0]
    except Exception:
        unit = None
    if unit not in _NIFTI_UNITS_MM:
        raise InputError(f"{path}: NIfTI xyzt_units {int(hdr['xyzt_units'])} does not give a length unit "
                         "(mm, meter or micron)")
    scale = _NIFTI_UNITS_MM[unit]
    if scale != 1.0:
        affine = np.diag([scale, scale, scale, 1.0]) @ affine
        warnings.append(f"{path}: coordinates are in {unit}s; converted to mm")
    return affine, warnings


