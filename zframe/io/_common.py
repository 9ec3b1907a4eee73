"""What every loader shares: the voxel budget and bounded decompression, printable
file names, Volume assembly (from an index affine too), and error text."""

from __future__ import annotations

import bz2
import logging
import os
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..volume import DIRECTION_TOLERANCE, Volume, spacing_problem

log = logging.getLogger("zframe.io")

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

_CHUNK = 2**20  # bytes read (and at most produced) per step of a bounded decompression
_IMAGE_SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".nhdr", ".hdr", ".img", ".mha", ".mhd", ".nia")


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


def _make_volume(voxels, origins, row_dir, col_dir, spacing, thickness, source, meta, warnings) -> Volume:
    """A Volume; any value the checks above missed still ends in an InputError naming
    the source, never in a bare ValueError."""
    try:
        return Volume(voxels, origins, row_dir, col_dir, spacing, thickness, source, meta, warnings)
    except (ValueError, TypeError) as exc:
        raise InputError(str(exc) if str(exc).startswith(source) else f"{source}: {exc}") from None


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

