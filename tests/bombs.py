"""Crafted hostile inputs for the memory/time bomb tests (issue 9, section 4).

Each maker writes one small file (or folder) into ``out`` and returns its path. Every
one is under 10 MB on disk and claims, or inflates to, far more than zframe may
allocate. They are built from the phantom and nibabel/pydicom/zlib so they are real
formats, not random bytes.
"""

from __future__ import annotations

import gzip
import json
import os
import resource
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np

#: Address-space limit of the child process (bytes): a safety net so that a regression
#: fails with MemoryError instead of swapping the machine. The assertions on the
#: message and on the peak RSS are what the tests check.
CHILD_ADDRESS_SPACE = 3 * 2**30

_RUNNER = r"""
import json, resource, sys
from zframe.cli import main
rc = main(sys.argv[2:])
ru = resource.getrusage(resource.RUSAGE_SELF)
with open(sys.argv[1], "w") as fh:
    json.dump({"rc": rc, "maxrss_mb": ru.ru_maxrss / 1024.0, "cpu_s": ru.ru_utime + ru.ru_stime}, fh)
"""


def run_measured(tmp_path: Path, *args, env=None) -> dict:
    """Run ``zframe ARGS`` in a fresh process; return rc, stdout, stderr, peak RSS (MB)
    and CPU seconds (user + system) of that process."""
    stats = tmp_path / f"stats-{os.getpid()}-{len(list(tmp_path.iterdir()))}.json"

    def limit():  # pragma: no cover - runs in the child
        resource.setrlimit(resource.RLIMIT_AS, (CHILD_ADDRESS_SPACE, CHILD_ADDRESS_SPACE))

    p = subprocess.run([sys.executable, "-c", _RUNNER, str(stats), *map(str, args)], capture_output=True,
                       text=True, timeout=300, preexec_fn=limit, env={**os.environ, **(env or {})})
    out = {"returncode": p.returncode, "stdout": p.stdout, "stderr": p.stderr}
    if stats.exists():
        out.update(json.loads(stats.read_text()))
        stats.unlink()
    return out


# ----------------------------------------------------------------- NIfTI
def _nifti1_header(shape, dtype=np.float64, affine=None, code=1):
    import nibabel as nib

    hdr = nib.Nifti1Header()
    hdr.set_data_dtype(dtype)
    hdr.set_data_shape(shape)
    a = np.diag([0.5, 0.5, 3.0, 1.0]) if affine is None else affine
    hdr.set_sform(a, code=code)
    hdr.set_qform(a, code=code)
    hdr["vox_offset"] = 352
    return hdr


def nifti_gz_claiming_huge(out: Path) -> Path:
    """A ~1 KB .nii.gz whose header claims 32767 x 32767 float64 (8.6 GB)."""
    hdr = _nifti1_header((32767, 32767, 1))
    p = out / "huge-claim.nii.gz"
    with gzip.open(p, "wb") as fh:
        fh.write(hdr.binaryblock + b"\0" * 4 + b"\0" * 1000)
    return p


def nifti_claiming_huge(out: Path) -> Path:
    """The same header in a 1 MB uncompressed .nii."""
    hdr = _nifti1_header((32767, 32767, 1))
    p = out / "huge-claim.nii"
    p.write_bytes(hdr.binaryblock + b"\0" * 4 + b"\0" * 2**20)
    return p


def nifti2_claiming_huge(out: Path) -> Path:
    """A NIfTI-2 header claiming 100000 x 100000 x 1 (int64 dims)."""
    import nibabel as nib

    hdr = nib.Nifti2Header()
    hdr.set_data_dtype(np.int16)
    hdr.set_data_shape((100000, 100000, 1))
    a = np.diag([0.5, 0.5, 3.0, 1.0])
    hdr.set_sform(a, code=1)
    hdr["vox_offset"] = 544
    p = out / "nifti2-huge.nii"
    p.write_bytes(hdr.binaryblock + b"\0" * 4 + b"\0" * 4096)
    return p


def nifti_gz_inflating(out: Path, claim=(4096, 4096, 8), inflate_bytes=512 * 2**20) -> Path:
    """A ~0.5 MB .nii.gz whose zero payload inflates to 0.5 GB; the header claims ``claim``
    (default: exactly the payload as uint8 x 4096 x 4096 x 32 / float32 ...)."""
    hdr = _nifti1_header(claim, dtype=np.float32)
    p = out / "inflating.nii.gz"
    comp = zlib.compressobj(9, zlib.DEFLATED, zlib.MAX_WBITS | 16)
    zero = bytes(2**20)
    with open(p, "wb") as fh:
        fh.write(comp.compress(hdr.binaryblock + b"\0" * 4))
        for _ in range(inflate_bytes // len(zero)):
            fh.write(comp.compress(zero))
        fh.write(comp.flush())
    return p


def nifti_gz_extension_bomb(out: Path) -> Path:
    """A .nii.gz whose one header extension claims 2 GB (nibabel reads what it claims)."""
    hdr = _nifti1_header((8, 8, 2), dtype=np.int16)
    hdr["vox_offset"] = 352 + 16
    ext = np.array([2**31 - 16, 0], "<i4").tobytes() + b"\0" * 8
    p = out / "extension.nii.gz"
    comp = zlib.compressobj(9, zlib.DEFLATED, zlib.MAX_WBITS | 16)
    zero = bytes(2**20)
    with open(p, "wb") as fh:
        fh.write(comp.compress(hdr.binaryblock + b"\x01\0\0\0" + ext))
        for _ in range(1024):
            fh.write(comp.compress(zero))
        fh.write(comp.flush())
    return p


# ----------------------------------------------------------------- NRRD
def _nrrd_header(sizes, encoding, type_="float", extra=""):
    return (
        "NRRD0004\n"
        f"type: {type_}\ndimension: {len(sizes)}\nspace: left-posterior-superior\n"
        f"sizes: {' '.join(map(str, sizes))}\n"
        "space directions: (0.5,0,0) (0,0.5,0) (0,0,3)\n"
        "space origin: (0,0,0)\n"
        f"endian: little\nencoding: {encoding}\n{extra}\n"
    ).encode()


def nrrd_gzip_bomb(out: Path) -> Path:
    """An NRRD whose header claims a small image but whose gzip payload inflates to 1 GB."""
    p = out / "bomb.nrrd"
    comp = zlib.compressobj(9, zlib.DEFLATED, zlib.MAX_WBITS | 16)
    zero = bytes(2**20)
    with open(p, "wb") as fh:
        fh.write(_nrrd_header((64, 64, 4), "gzip"))
        for _ in range(1024):
            fh.write(comp.compress(zero))
        fh.write(comp.flush())
    return p


def nrrd_claiming_huge(out: Path) -> Path:
    """A raw NRRD claiming 30000 x 30000 x 30 floats with 1 MB of data."""
    p = out / "huge-claim.nrrd"
    p.write_bytes(_nrrd_header((30000, 30000, 30), "raw") + b"\0" * 2**20)
    return p


def nrrd_raw_short(out: Path) -> Path:
    """A raw NRRD claiming 2048 x 2048 x 4 floats (64 MB, under the cap) with 1 MB of data."""
    p = out / "short.nrrd"
    p.write_bytes(_nrrd_header((2048, 2048, 4), "raw") + b"\0" * 2**20)
    return p


# ----------------------------------------------------------------- DICOM
def _mr_dataset(rows, cols, pixel_bytes=b"", frames=None):
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.4"
    meta.MediaStorageSOPInstanceUID = generate_uid(entropy_srcs=["zframe-bomb", str(rows), str(cols)])
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = meta.MediaStorageSOPClassUID
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = "MR"
    ds.SeriesInstanceUID = generate_uid(entropy_srcs=["zframe-bomb-series"])
    ds.ImagePositionPatient = ["0", "0", "0"]
    ds.ImageOrientationPatient = ["1", "0", "0", "0", "1", "0"]
    ds.PixelSpacing = ["0.5", "0.5"]
    ds.SliceThickness = "3"
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.Rows, ds.Columns = rows, cols
    if frames:
        ds.NumberOfFrames = frames
    ds.BitsAllocated = ds.BitsStored = 16
    ds.HighBit = 15
    ds.PixelRepresentation = 0
    ds.PixelData = pixel_bytes
    return ds


def dicom_deflated_bomb(out: Path, side=16384) -> Path:
    """A deflated (1.2.840.10008.1.2.1.99) DICOM of side x side 16-bit zero pixels:
    0.5 GB inflated from about 0.5 MB."""
    import pydicom
    from pydicom.filebase import DicomBytesIO
    from pydicom.filewriter import write_dataset
    from pydicom.uid import DeflatedExplicitVRLittleEndian

    ds = _mr_dataset(side, side)
    del ds.PixelData
    # the dataset body, then the PixelData element written by hand and deflated in a stream
    buf = DicomBytesIO()
    buf.is_little_endian, buf.is_implicit_VR = True, False
    write_dataset(buf, ds)
    n = side * side * 2
    pixel_header = b"\xe0\x7f\x10\x00" + b"OW" + b"\0\0" + n.to_bytes(4, "little")
    comp = zlib.compressobj(9, zlib.DEFLATED, -zlib.MAX_WBITS)
    p = out / "deflated.dcm"
    meta_ds = pydicom.dataset.FileDataset(str(p), pydicom.Dataset(), file_meta=ds.file_meta, preamble=b"\0" * 128)
    meta_ds.file_meta.TransferSyntaxUID = DeflatedExplicitVRLittleEndian
    head = DicomBytesIO()
    head.write(b"\0" * 128 + b"DICM")
    pydicom.filewriter.write_file_meta_info(head, meta_ds.file_meta, enforce_standard=True)
    zero = bytes(2**20)
    with open(p, "wb") as fh:
        fh.write(head.getvalue())
        fh.write(comp.compress(buf.getvalue() + pixel_header))
        left = n
        while left:
            k = min(left, len(zero))
            fh.write(comp.compress(zero[:k]))
            left -= k
        fh.write(comp.flush())
    return p


def dicom_claiming_huge(out: Path) -> Path:
    """An uncompressed DICOM whose header claims 65535 x 65535 x 1000 frames, 1 MB of pixels."""
    ds = _mr_dataset(65535, 65535, b"\0" * 2**20, frames=1000)
    p = out / "huge-claim.dcm"
    ds.save_as(p, enforce_file_format=True)
    return p


def dicom_rle_series_over_cap(out: Path, n_files=40, side=1024) -> Path:
    """A folder of RLE-compressed slices, each tiny on disk, together over a low cap
    (the caller sets ZFRAME_MAX_VOXELS below n_files x side x side)."""
    from pydicom.uid import RLELossless, generate_uid

    d = out / "rle-series"
    d.mkdir()
    for i in range(n_files):
        ds = _mr_dataset(side, side, np.zeros((side, side), np.uint16).tobytes())
        ds.SOPInstanceUID = generate_uid(entropy_srcs=["rle", str(i)])
        ds.file_meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
        ds.ImagePositionPatient = ["0", "0", str(3 * i)]
        ds.compress(RLELossless)
        ds.save_as(d / f"IM{i:04d}.dcm", enforce_file_format=True)
    return d
