"""Reading and writing image volumes: DICOM (folders, single and multi-frame files),
NIfTI and NRRD, always into a :class:`~zframe.volume.Volume` with exact LPS geometry.

Everything the loaders cannot use raises :class:`~zframe.errors.InputError` with the
file, the tag and what to do. Everything they can use but that deserves attention (a
skipped corrupt file, a gap between slices, duplicates) is recorded in
``Volume.warnings``.

Hostile input is bounded before it costs anything:

- **Geometry is never invented.** An image without patient coordinates (NIfTI with
  ``qform_code = sform_code = 0``, NRRD without ``space``/``space directions``/``space
  origin``, DICOM without ImagePositionPatient/ImageOrientationPatient/PixelSpacing) is
  refused; spacings outside :data:`~zframe.volume.MIN_SPACING_MM` ..
  :data:`~zframe.volume.MAX_SPACING_MM` and direction cosines off by more than
  :data:`~zframe.volume.DIRECTION_TOLERANCE` are refused naming the tag.
- **Sizes are checked before allocating.** Every header's claimed image size is checked
  against :data:`MAX_VOXELS` (override: ``load(..., max_voxels=N)`` or the
  ``ZFRAME_MAX_VOXELS`` environment variable) and, for uncompressed data, against the
  file size, before any pixel is read; compressed streams (gzip, bzip2, deflated DICOM)
  are decompressed with a bounded reader, never more than the claim.

Output helpers write files atomically (temporary file + rename in the same folder) and
never replace an existing file unless asked.
"""

from __future__ import annotations

import bz2
import datetime as _dt
import logging
import os
import tempfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .volume import DIRECTION_TOLERANCE, Volume, direction_problem, position_problem, spacing_problem

__all__ = [
    "MAX_HEADER_BYTES",
    "MAX_VOXELS",
    "MAX_VOXELS_ENV",
    "MultipleSeriesError",
    "SeriesInfo",
    "format_ds",
    "input_paths",
    "list_series",
    "load",
    "printable",
    "write_dicom_series",
    "write_nifti",
    "write_output",
]

log = logging.getLogger(__name__)

#: Default largest image :func:`load` accepts, in voxels (slices x rows x columns, all
#: files of a series together): 2**24 = 16.8 million, 64 MiB as float32, e.g. 64 slices
#: of 512 x 512 or a 3D scan of 256 x 256 x 256. Z-frame scans are a few slices. The
#: limit bounds what any file, however small, can make zframe do: at the limit a load and
#: localization stays well under 1 GB of memory and about 10 s. Every header's claim is
#: checked against it before any pixel data is read or decompressed.
MAX_VOXELS = 2**24

#: Environment variable that overrides :data:`MAX_VOXELS` (a positive whole number).
MAX_VOXELS_ENV = "ZFRAME_MAX_VOXELS"

#: Largest header part accepted beyond the image data, bytes: NIfTI extensions, DICOM
#: elements other than the pixels of a deflated file, an NRRD byte skip. 16 MiB; real
#: headers take kilobytes.
MAX_HEADER_BYTES = 16 * 2**20

_MR_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.4"
_ENHANCED_MR_STORAGE = "1.2.840.10008.5.1.4.1.1.4.1"
_DEFLATED = "1.2.840.10008.1.2.1.99"
_POS_TOL_MM = 1e-3
_CHUNK = 2**20  # bytes read (and at most produced) per step of a bounded decompression
_IMAGE_SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".nhdr", ".hdr", ".img", ".mha", ".mhd", ".nia")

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


def load(path: str | os.PathLike, series: str | None = None, *, max_voxels: int | None = None) -> Volume:
    """Load an image volume with its voxel -> LPS geometry.

    Parameters
    ----------
    path : path-like
        A folder of DICOM files (searched recursively; other files are ignored and
        counted), a single DICOM file (classic or multi-frame Enhanced MR), a NIfTI
        file (``.nii``, ``.nii.gz``, or a ``.hdr``/``.img`` pair) or an NRRD file
        (``.nrrd``, ``.nhdr``).
    series : str, optional
        SeriesInstanceUID to pick when a DICOM folder holds several series.
    max_voxels : int, optional
        Largest image accepted, voxels (all slices together). Default: the
        ``ZFRAME_MAX_VOXELS`` environment variable if set, else :data:`MAX_VOXELS`.
        Checked against the headers before any pixel data is read.

    Returns
    -------
    Volume
        Slices sorted by position along the slice normal (never by file name or
        InstanceNumber), real-world values (RescaleSlope/Intercept applied), float32.

    Raises
    ------
    InputError
        Missing path, no usable images, several series without ``series=``
        (:class:`MultipleSeriesError`), missing or implausible geometry, an image
        larger than ``max_voxels``, inconsistent slices, undecodable pixel data.
    TypeError
        ``path``, ``series`` or ``max_voxels`` of the wrong type.
    """
    p = _as_path(path)
    if series is not None and not isinstance(series, str):
        raise TypeError(f"series must be a SeriesInstanceUID string or None, got {type(series).__name__}")
    budget = _VoxelBudget(_voxel_limit(max_voxels))
    if not p.exists():
        raise InputError(f"{p}: no such file or folder")
    if p.is_dir():
        vol = _load_dicom_folder(p, series, budget)
    elif not p.is_file():
        raise InputError(f"{p}: not a regular file or folder (a device, pipe or socket); pass an image file")
    elif _file_kind(p) == "nifti":
        vol = _load_nifti(p, budget)
    elif _file_kind(p) == "nrrd":
        vol = _load_nrrd(p, budget)
    else:
        vol = _load_dicom_files([p], source=str(p), series=series, budget=budget)
    return _printable_volume(vol)


def input_paths(path: str | os.PathLike) -> list[Path]:
    """Every file or folder that loading ``path`` reads, resolved (symlinks followed).

    A folder stands for everything inside it; an NRRD header (``.nhdr``) brings its
    detached data file, a NIfTI ``.hdr`` its ``.img``. Used to refuse writing an output
    over an input.
    """
    p = _as_path(path)
    out = [p.resolve()]
    if p.is_file():
        kind = _file_kind(p)
        if kind == "nrrd":
            try:
                import nrrd

                with open(p, "rb") as fh:
                    header = nrrd.read_header(fh)
                data_file = header.get("datafile", header.get("data file"))
                if data_file:
                    out.append(_nrrd_data_path(p, str(data_file)).resolve())
            except Exception:  # an unreadable header reads nothing more
                pass
        elif kind == "nifti" and p.suffix.lower() in (".hdr", ".img"):
            for suffix in (".hdr", ".img"):
                out.append(p.with_suffix(suffix).resolve())
    return list(dict.fromkeys(out))


def printable(text: str) -> str:
    """``text`` safe to encode as UTF-8: bytes of a non-UTF-8 file name (which Python
    keeps as lone surrogates) are shown as ``\\xNN``.

    >>> import os
    >>> printable(os.fsdecode(b"scan-\\xff"))
    'scan-\\\\xff'
    """
    text = str(text)
    try:
        text.encode("utf-8")
        return text
    except UnicodeEncodeError:
        pass
    try:
        return text.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")
    except UnicodeEncodeError:  # surrogates that did not come from a file name
        return text.encode("utf-8", "backslashreplace").decode("utf-8")


def _printable_volume(vol: Volume) -> Volume:
    """The Volume with its source and warnings safe to write as UTF-8 (file names that
    are not UTF-8 shown escaped), so every report and JSON built from it can be written."""
    texts = [vol.source, *vol.warnings]
    if all(printable(t) == t for t in texts):
        return vol
    return Volume(vol.voxels, vol.origins_lps, vol.row_dir, vol.col_dir, vol.pixel_spacing_mm,
                  vol.slice_thickness_mm, printable(vol.source), vol.meta, tuple(printable(w) for w in vol.warnings))


def _as_path(path) -> Path:
    if isinstance(path, bytes):
        path = os.fsdecode(path)
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"path must be a file or folder path (str or os.PathLike), got {type(path).__name__}")
    return Path(path)


def _file_kind(p: Path) -> str:
    name = p.name.lower()
    if name.endswith((".nii", ".nii.gz", ".hdr", ".img", ".hdr.gz", ".img.gz")):
        return "nifti"
    if name.endswith((".nrrd", ".nhdr")):
        return "nrrd"
    return "dicom"


def _voxel_limit(max_voxels) -> int:
    if max_voxels is None:
        env = os.environ.get(MAX_VOXELS_ENV, "").strip()
        if not env:
            return MAX_VOXELS
        try:
            value = int(env)
        except ValueError:
            value = 0
        if value <= 0:
            raise InputError(f"{MAX_VOXELS_ENV}={env!r}: must be a positive whole number of voxels")
        return value
    if isinstance(max_voxels, (bool, np.bool_)) or not isinstance(max_voxels, (int, np.integer)):
        raise TypeError(f"max_voxels must be a positive int, got {max_voxels!r}")
    if max_voxels <= 0:
        raise ValueError(f"max_voxels must be positive, got {max_voxels}")
    return int(max_voxels)


@dataclass
class _VoxelBudget:
    """The voxels a load may still allocate; every header claims its share up front."""

    limit: int
    used: int = 0

    def claim(self, n_voxels: int, where, what: str) -> None:
        """Take ``n_voxels`` (``what`` describes them, e.g. "512 x 512 x 3") or refuse."""
        if n_voxels > self.limit - self.used:
            total = self.used + n_voxels
            raise InputError(
                f"{where}: {what} claims {total:,} voxels, more than zframe's limit of {self.limit:,} "
                f"(io.MAX_VOXELS); refused before reading the pixel data. If the image is real, raise the "
                f"limit: {MAX_VOXELS_ENV}={_round_up(total)} (or load(..., max_voxels=...))"
            )
        self.used += n_voxels

    @property
    def max_bytes(self) -> int:
        """Largest pixel data accepted for the remaining voxels, at up to 8 bytes each."""
        return (self.limit - self.used) * 8


def _round_up(n: int) -> int:
    """``n`` rounded up to two significant digits (a limit to suggest)."""
    step = 10 ** max(len(str(n)) - 2, 0)
    return -(-n // step) * step


def _prod(values) -> int:
    out = 1
    for v in values:
        out *= int(v)
    return out


# ---------------------------------------------------------------- bounded decompression
def _inflate(fh, n_bytes: int, codec: str, where, what: str = "the compressed data") -> bytearray:
    """Decompress exactly the first ``n_bytes`` of the stream in ``fh`` (``codec``:
    ``"gzip"``, ``"deflate"`` (raw, DICOM) or ``"bzip2"``), never producing more.

    Memory is ``n_bytes`` plus one chunk, whatever the compression ratio. A stream
    that ends early raises :class:`InputError` naming ``where``.
    """
    out = bytearray(n_bytes)
    view = memoryview(out)
    filled = 0
    dec = _decompressor(codec)
    pending = b""
    try:
        while filled < n_bytes:
            if dec.eof:  # end of one gzip/bzip2 member; concatenated members may follow
                pending = dec.unused_data or fh.read(_CHUNK)
                if not pending:
                    break
                dec = _decompressor(codec)
            if not pending and _needs_input(dec):
                pending = fh.read(_CHUNK)
                if not pending:
                    break
            chunk = dec.decompress(pending, min(n_bytes - filled, _CHUNK))
            pending = getattr(dec, "unconsumed_tail", b"")
            view[filled:filled + len(chunk)] = chunk
            filled += len(chunk)
    except InputError:
        raise
    except (zlib.error, OSError, EOFError, ValueError) as exc:
        raise InputError(f"{where}: {what} cannot be decompressed ({_short(exc)}); the file is damaged") from None
    if filled < n_bytes:
        raise InputError(
            f"{where}: {what} ends after {filled:,} of the {n_bytes:,} bytes the header claims "
            "(truncated file, or a header that claims more than the file holds)"
        )
    return out


def _inflated_size(fh, codec: str, limit: int, where, what: str) -> int:
    """Size of the decompressed stream in ``fh``, reading at most ``limit`` + 1 bytes of
    output in chunks (nothing is kept); InputError when it exceeds ``limit``."""
    dec = _decompressor(codec)
    total = 0
    pending = b""
    try:
        while True:
            if dec.eof:
                break
            if not pending and _needs_input(dec):
                pending = fh.read(_CHUNK)
                if not pending:
                    break
            chunk = dec.decompress(pending, _CHUNK)
            pending = getattr(dec, "unconsumed_tail", b"")
            total += len(chunk)
            if total > limit:
                raise InputError(
                    f"{where}: {what} inflates to more than {limit:,} bytes, more than any image within "
                    f"zframe's limit; refused before decoding (a decompression bomb, or raise "
                    f"{MAX_VOXELS_ENV} if the image is real)"
                )
    except InputError:
        raise
    except (zlib.error, OSError, EOFError, ValueError) as exc:
        raise InputError(f"{where}: {what} cannot be decompressed ({_short(exc)}); the file is damaged") from None
    return total


def _decompressor(codec: str):
    if codec == "gzip":
        return zlib.decompressobj(zlib.MAX_WBITS | 16)
    if codec == "deflate":
        return zlib.decompressobj(-zlib.MAX_WBITS)
    if codec == "bzip2":
        return bz2.BZ2Decompressor()
    raise ValueError(f"unknown codec {codec!r}")  # pragma: no cover


def _needs_input(dec) -> bool:
    # bz2 says so; zlib has buffered output only while unconsumed input is pending
    return getattr(dec, "needs_input", True)


# ---------------------------------------------------------------- DICOM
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
    return pydicom.dcmread(path, stop_before_pixels=stop_before_pixels)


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


def _make_volume(voxels, origins, row_dir, col_dir, spacing, thickness, source, meta, warnings) -> Volume:
    """A Volume; any value the checks above missed still ends in an InputError naming
    the source, never in a bare ValueError."""
    try:
        return Volume(voxels, origins, row_dir, col_dir, spacing, thickness, source, meta, warnings)
    except (ValueError, TypeError) as exc:
        raise InputError(str(exc) if str(exc).startswith(source) else f"{source}: {exc}") from None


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


def _clean_nans(voxels, source):
    """Set NaN/infinite voxels to 0 (in place: the caller owns ``voxels``)."""
    bad = ~np.isfinite(voxels)
    n_bad = int(np.count_nonzero(bad))
    if not n_bad:
        return voxels, []
    voxels[bad] = 0.0
    return voxels, [f"{source}: {n_bad} NaN/infinite voxel value(s) set to 0"]


def _with_warnings(vol: Volume, extra: list[str]) -> Volume:
    if not extra:
        return vol
    return Volume(
        vol.voxels, vol.origins_lps, vol.row_dir, vol.col_dir, vol.pixel_spacing_mm,
        vol.slice_thickness_mm, vol.source, vol.meta, tuple(extra) + tuple(vol.warnings),
    )


# ---------------------------------------------------------------- NIfTI / NRRD
def _volume_from_ijk_affine(data_ijk, affine_lps, source, thickness=None, meta=None, warnings=()) -> Volume:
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
        raise InputError(f"{source}: the voxel-to-world affine contains NaN or infinite values")
    ci, cj, ck = a[:3, 0], a[:3, 1], a[:3, 2]
    si, sj, sk = (float(np.linalg.norm(c)) for c in (ci, cj, ck))
    for name, s in (("i (columns)", si), ("j (rows)", sj)):
        problem = spacing_problem(s)
        if problem is not None:
            raise InputError(f"{source}: the voxel size along axis {name} {problem}; the header is broken")
    if sk <= 0:
        raise InputError(f"{source}: the voxel-to-world affine has a zero-length slice axis")
    row_dir, col_dir = ci / si, cj / sj
    cos = float(row_dir @ col_dir)
    if abs(cos) > DIRECTION_TOLERANCE:
        raise InputError(
            f"{source}: image axes i and j are not perpendicular (in-plane shear, cos = {cos:.4f}, "
            f"tolerance {DIRECTION_TOLERANCE:g}); resample the image to an orthogonal grid first"
        )
    normal = np.cross(row_dir, col_dir)
    step = float(ck @ normal)
    if abs(step) < 1e-6:
        raise InputError(f"{source}: the slice axis lies in the image plane; not a stack of slices")
    problem = spacing_problem(abs(step))
    if problem is not None:
        raise InputError(f"{source}: the slice spacing (voxel size along axis k) {problem}; the header is broken")
    warnings = list(warnings)
    if np.linalg.norm(ck - step * normal) > 1e-3 * abs(step):
        warnings.append(f"{source}: slice axis is sheared relative to the image plane; slice origins used as given")
    n = data.shape[2]
    origins = a[:3, 3] + np.arange(n)[:, None] * ck
    kji = np.transpose(data, (2, 1, 0))
    if step < 0:  # flipped slice axis: store slices in increasing position along the normal
        kji = kji[::-1]
        origins = origins[::-1]
    voxels = np.ascontiguousarray(kji, dtype=np.float32)
    if voxels is data or np.shares_memory(voxels, data):
        voxels = voxels.copy()
    del data, kji
    voxels, nan_warning = _clean_nans(voxels, source)
    warnings.extend(nan_warning)
    th = float(thickness) if thickness else abs(step)
    return _make_volume(voxels, np.ascontiguousarray(origins), row_dir, col_dir, (sj, si), th, source,
                        meta or {}, tuple(warnings))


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


_NRRD_SPACES = {
    "left-posterior-superior": np.array([1.0, 1.0, 1.0]),
    "lps": np.array([1.0, 1.0, 1.0]),
    "right-anterior-superior": np.array([-1.0, -1.0, 1.0]),
    "ras": np.array([-1.0, -1.0, 1.0]),
    "left-anterior-superior": np.array([1.0, -1.0, 1.0]),
    "las": np.array([1.0, -1.0, 1.0]),
}
_NRRD_UNITS_MM = {"mm": 1.0, "millimeter": 1.0, "millimeters": 1.0, "cm": 10.0, "m": 1000.0, "meter": 1000.0,
                  "um": 1e-3, "micron": 1e-3, "µm": 1e-3, "": 1.0}


def _nrrd_data_path(header_path: Path, data_file: str) -> Path:
    p = Path(data_file)
    return p if p.is_absolute() else header_path.parent / p


def _load_nrrd(path: Path, budget: _VoxelBudget) -> Volume:
    import nrrd

    try:
        with open(path, "rb") as fh:
            header = nrrd.read_header(fh)
            data_start = fh.tell()
    except Exception as exc:
        raise InputError(f"{path}: not a readable NRRD file ({_short(exc)})") from None
    # 1. Sizes, before anything is allocated.
    try:
        sizes = [int(s) for s in np.atleast_1d(header["sizes"])]
        dtype = np.dtype(nrrd.reader._determine_datatype(header))
    except Exception as exc:
        raise InputError(f"{path}: NRRD header has no usable 'sizes'/'type' ({_short(exc)})") from None
    if int(header.get("dimension", len(sizes))) != len(sizes) or any(s < 1 for s in sizes):
        raise InputError(f"{path}: NRRD sizes {sizes} do not match dimension {header.get('dimension')}")
    if dtype.kind not in "iuf":
        raise InputError(f"{path}: NRRD type {header.get('type')!r} is not a grey-level image")
    # 2. Geometry: a patient space, one direction per spatial axis, an origin.
    space = str(header.get("space", "")).lower()
    if space not in _NRRD_SPACES:
        raise InputError(
            f"{path}: NRRD 'space' field is {space or 'missing'!r}; zframe needs a patient space "
            "(left-posterior-superior or right-anterior-superior) to place the image"
        )
    missing = [k for k in ("space directions", "space origin") if header.get(k) is None]
    if missing:
        raise InputError(f"{path}: NRRD header lacks {' and '.join(repr(m) for m in missing)}; "
                         "the image cannot be placed in patient space")
    try:
        dirs = np.array([d if d is not None else [np.nan] * 3 for d in header["space directions"]], float)
        origin = np.asarray(header["space origin"], float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{path}: NRRD 'space directions'/'space origin' unreadable ({_short(exc)})") from None
    if dirs.ndim != 2 or dirs.shape != (len(sizes), 3) or origin.shape != (3,):
        raise InputError(f"{path}: NRRD has {len(sizes)} axes; 'space directions' must give one 3-vector per "
                         f"axis ('none' for a non-spatial axis) and 'space origin' one 3-vector")
    spatial_axes = [i for i in range(len(sizes)) if np.isfinite(dirs[i]).all()]
    other_axes = [i for i in range(len(sizes)) if i not in spatial_axes]
    bad = [i for i in other_axes if not np.isnan(dirs[i]).all()]
    if bad:
        raise InputError(f"{path}: NRRD 'space directions' of axis {bad[0]} is not finite")
    if any(sizes[i] != 1 for i in other_axes):
        raise InputError(f"{path}: NRRD has non-spatial axes {other_axes} of sizes "
                         f"{[sizes[i] for i in other_axes]} (colour, time, ...); zframe reads one grey 3D image")
    if len(spatial_axes) not in (2, 3):
        raise InputError(f"{path}: NRRD has {len(spatial_axes)} spatial axes; zframe needs 2 or 3")
    if not np.isfinite(origin).all():
        raise InputError(f"{path}: NRRD 'space origin' {origin.tolist()} is not finite")
    spatial_sizes = [sizes[i] for i in spatial_axes]
    budget.claim(_prod(spatial_sizes), path, f"the NRRD header (sizes {' x '.join(map(str, sizes))})")
    units = [str(u).strip().lower() for u in (header.get("space units") or [])]
    unknown = [u for u in units if u not in _NRRD_UNITS_MM]
    if unknown or len(set(_NRRD_UNITS_MM[u] for u in units)) > 1:
        raise InputError(f"{path}: NRRD 'space units' {units} are not one length unit (mm)")
    scale = _NRRD_UNITS_MM[units[0]] if units else 1.0
    flip = _NRRD_SPACES[space]
    a = np.eye(4)
    a[:3, :2] = (dirs[spatial_axes[:2]] * flip * scale).T
    a[:3, 3] = origin * flip * scale
    warnings = []
    thick = _nrrd_thickness(header, spatial_axes, scale, path)
    if len(spatial_axes) == 3:
        a[:3, 2] = dirs[spatial_axes[2]] * flip * scale
    else:  # one slice: its normal, scaled by the thickness when known
        n = np.cross(a[:3, 0], a[:3, 1])
        a[:3, 2] = n / np.linalg.norm(n) * (thick or 1.0)
        if thick is None:
            warnings.append(f"{path}: a single NRRD slice without 'thicknesses'; assuming 1 mm")
    if scale != 1.0:
        warnings.append(f"{path}: coordinates are in {units[0]}; converted to mm")
    # 3. The data, bounded by the claim.
    data = _nrrd_data(path, header, data_start, sizes, dtype)
    data = data.reshape(spatial_sizes + [1] * (3 - len(spatial_sizes)), order="F") if other_axes or \
        len(spatial_sizes) == 2 else data
    return _volume_from_ijk_affine(data, a, str(path), thickness=thick, meta={"format": "nrrd"},
                                   warnings=warnings)


def _nrrd_thickness(header, spatial_axes, scale, path):
    if "thicknesses" not in header:
        return None
    try:
        t = [float(x) for x in np.atleast_1d(header["thicknesses"])]
    except (TypeError, ValueError):
        return None
    k = spatial_axes[2] if len(spatial_axes) == 3 else spatial_axes[-1] + 1
    if k >= len(t) or not np.isfinite(t[k]):
        return None
    problem = spacing_problem(t[k] * scale)
    if problem is not None:
        raise InputError(f"{path}: NRRD 'thicknesses' of the slice axis {problem}; the header is broken")
    return t[k] * scale


def _nrrd_data(path: Path, header, data_start: int, sizes, dtype) -> np.ndarray:
    """The NRRD data as a Fortran-ordered (x fastest) array of ``sizes``, reading or
    decompressing no more than the sizes claim (plus the byte skip)."""
    n = _prod(sizes)
    n_bytes = n * dtype.itemsize
    encoding = str(header.get("encoding", "raw")).lower()
    codecs = {"raw": None, "gzip": "gzip", "gz": "gzip", "bzip2": "bzip2", "bz2": "bzip2",
              "ascii": "text", "text": "text", "txt": "text"}
    if encoding not in codecs:
        raise InputError(f"{path}: NRRD encoding {encoding!r} is not supported (raw, gzip, bzip2, ascii)")
    codec = codecs[encoding]
    data_file = header.get("datafile", header.get("data file"))
    source = path
    if data_file is not None:
        data_file = str(data_file)
        if data_file.upper().startswith("LIST") or " " in data_file.strip():
            raise InputError(f"{path}: NRRD 'data file' {data_file!r} lists several files; zframe reads one "
                             "data file: save the image as a single .nrrd")
        source = _nrrd_data_path(path, data_file)
        if not source.is_file():
            raise InputError(f"{path}: NRRD data file {source} does not exist or is not a regular file")
        data_start = 0
    try:
        line_skip = int(header.get("lineskip", header.get("line skip", 0)))
        byte_skip = int(header.get("byteskip", header.get("byte skip", 0)))
    except (TypeError, ValueError):
        raise InputError(f"{path}: NRRD 'line skip'/'byte skip' is not an integer") from None
    if line_skip < 0 or byte_skip < -1 or byte_skip > MAX_HEADER_BYTES:
        raise InputError(f"{path}: NRRD 'line skip' {line_skip} / 'byte skip' {byte_skip} out of range")
    size = source.stat().st_size
    with open(source, "rb") as fh:
        fh.seek(data_start)
        for _ in range(line_skip):
            fh.readline(MAX_HEADER_BYTES)
        if codec is None:
            if byte_skip == -1:
                start = size - n_bytes
            else:
                start = fh.tell() + byte_skip
            if start < 0 or size - start < n_bytes:
                raise InputError(
                    f"{source}: the NRRD header claims {n_bytes:,} bytes of {dtype} data (sizes "
                    f"{' x '.join(map(str, sizes))}), but the file holds {max(size - max(start, 0), 0):,} after the "
                    "header: truncated, or the header is wrong"
                )
            fh.seek(start)
            data = np.fromfile(fh, dtype, count=n)
        elif codec == "text":
            data = np.fromfile(fh, dtype, count=n, sep=" ")
        else:
            if byte_skip == -1:  # the data are the last n_bytes of the decompressed stream
                total = _inflated_size(fh, codec, n_bytes + MAX_HEADER_BYTES, source, f"the {encoding} data")
                fh.seek(data_start)
                for _ in range(line_skip):
                    fh.readline(MAX_HEADER_BYTES)
                byte_skip = total - n_bytes
                if byte_skip < 0:
                    raise InputError(f"{source}: the {encoding} data holds {total:,} bytes; the header claims "
                                     f"{n_bytes:,}")
            raw = _inflate(fh, byte_skip + n_bytes, codec, source, f"the {encoding} data")
            data = np.frombuffer(raw, dtype, count=n, offset=byte_skip)
    if data.size != n:
        raise InputError(f"{source}: the NRRD data holds {data.size:,} values; the header claims {n:,} "
                         f"(sizes {' x '.join(map(str, sizes))})")
    return data.reshape(sizes, order="F")


def _short(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    text = (text[0] if text else type(exc).__name__)
    # pydicom suggests its own force=True; zframe's --force means something else.
    cut = text.find("Use force=True")
    if cut >= 0:
        text = text[:cut].rstrip(" .,;") or "not a DICOM file"
    return text[:200]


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
