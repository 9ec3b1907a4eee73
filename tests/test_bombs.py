"""Memory and time bombs (issue 9, section 4): small files that claim, or inflate to,
far more than zframe may allocate.

Each case writes one crafted file (under 10 MB) into ``tmp_path`` and runs
``zframe localize`` on it in a fresh process, which reports its own peak resident
memory (``ru_maxrss``) and CPU time. Required: a clear exit (2 with the stated reason,
or 1 when the bounded read found nothing), peak memory under 1 GB and under 10 s of
CPU. The child also runs under an address-space limit (``CHILD_ADDRESS_SPACE``) so that
a regression fails here instead of exhausting the machine; a run that hit that limit
would end in MemoryError, which the message checks reject.
"""

from __future__ import annotations

import bz2
import gzip
import json
import os
import resource
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

from zframe import io, phantom
from zframe.io._common import _inflate

#: Address-space limit of the measured child process, bytes (a safety net only).
CHILD_ADDRESS_SPACE = 3 * 2**30
#: The issue's bounds for any input under 10 MB.
MAX_PEAK_MB = 1024
MAX_CPU_S = 10.0

_RUNNER = r"""
import json, resource, sys
from zframe.cli import main
rc = main(sys.argv[2:])
ru = resource.getrusage(resource.RUSAGE_SELF)
with open(sys.argv[1], "w") as fh:
    json.dump({"rc": rc, "maxrss_mb": ru.ru_maxrss / 1024.0, "cpu_s": ru.ru_utime + ru.ru_stime}, fh)
"""


def run_measured(tmp_path: Path, *args, env=None) -> dict:
    """Run ``zframe ARGS`` in a fresh process: exit code, stdout, stderr, peak RSS (MB)
    and CPU seconds (user + system) of that process."""
    stats = tmp_path / "stats.json"

    def limit():  # runs in the child
        resource.setrlimit(resource.RLIMIT_AS, (CHILD_ADDRESS_SPACE, CHILD_ADDRESS_SPACE))

    p = subprocess.run([sys.executable, "-c", _RUNNER, str(stats), *map(str, args)], capture_output=True,
                       text=True, timeout=300, preexec_fn=limit, env={**os.environ, **(env or {})})
    assert stats.exists(), f"the child died (exit {p.returncode}): {p.stderr[-2000:]}"
    out = {"returncode": p.returncode, "stdout": p.stdout, "stderr": p.stderr, **json.loads(stats.read_text())}
    stats.unlink()
    return out


# ----------------------------------------------------------------- compressed zeros, fast
def _zero_chunks(kind: str, n_bytes: int, prefix: bytes = b"") -> bytes:
    """A valid ``kind`` ("gzip" or raw "deflate") stream of ``prefix`` followed by
    ``n_bytes`` zeros, built from one compressed 16 MiB block repeated (a full flush
    resets the compressor, so every block of zeros compresses to the same bytes): half
    a gigabyte takes a fraction of a second to build."""
    block = 16 * 2**20
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    parts = [c.compress(prefix) + c.flush(zlib.Z_FULL_FLUSH)]
    full, rest = divmod(n_bytes, block)
    if full:
        chunk = c.compress(bytes(block)) + c.flush(zlib.Z_FULL_FLUSH)
        if full > 1:
            again = c.compress(bytes(block)) + c.flush(zlib.Z_FULL_FLUSH)
            assert again == chunk  # so the repeats below are what the compressor would write
        parts.extend([chunk] * full)
    parts.append(c.compress(bytes(rest)) + c.flush())
    body = b"".join(parts)
    if kind == "deflate":
        return body
    crc = zlib.crc32(prefix)
    zeros = bytes(block)
    for _ in range(full):
        crc = zlib.crc32(zeros, crc)
    crc = zlib.crc32(bytes(rest), crc)
    size = (len(prefix) + n_bytes) % 2**32
    return b"\x1f\x8b\x08\x00\x00\x00\x00\x00\x02\xff" + body + crc.to_bytes(4, "little") + size.to_bytes(4, "little")


# ----------------------------------------------------------------- NIfTI
def _nifti1_header(shape, dtype=np.float64, vox_offset=352):
    import nibabel as nib

    hdr = nib.Nifti1Header()
    hdr.set_data_dtype(dtype)
    hdr.set_data_shape(shape)
    a = np.diag([0.5, 0.5, 3.0, 1.0])
    hdr.set_sform(a, code=1)
    hdr.set_qform(a, code=1)
    hdr["vox_offset"] = vox_offset
    return hdr


def nifti_gz_claiming_huge(out: Path) -> Path:
    """A 1 KB .nii.gz whose header claims 32767 x 32767 float64 (8.6 GB)."""
    p = out / "claim.nii.gz"
    with gzip.open(p, "wb") as fh:
        fh.write(_nifti1_header((32767, 32767, 1)).binaryblock + bytes(4) + bytes(1000))
    return p


def nifti_claiming_huge(out: Path) -> Path:
    """The same header in a 1 MB uncompressed .nii."""
    p = out / "claim.nii"
    p.write_bytes(_nifti1_header((32767, 32767, 1)).binaryblock + bytes(4) + bytes(2**20))
    return p


def nifti2_claiming_huge(out: Path) -> Path:
    """A NIfTI-2 header claiming 100000 x 100000 int16 (its dims are 64-bit)."""
    import nibabel as nib

    hdr = nib.Nifti2Header()
    hdr.set_data_dtype(np.int16)
    hdr.set_data_shape((100000, 100000, 1))
    hdr.set_sform(np.diag([0.5, 0.5, 3.0, 1.0]), code=1)
    hdr["vox_offset"] = 544
    p = out / "claim2.nii"
    p.write_bytes(hdr.binaryblock + bytes(4) + bytes(4096))
    return p


def nifti_gz_over_cap(out: Path) -> Path:
    """A 0.5 MB .nii.gz inflating to 0.5 GB, exactly what its header claims
    (4096 x 4096 x 8 float32: over the voxel cap)."""
    p = out / "over-cap.nii.gz"
    p.write_bytes(_zero_chunks("gzip", 4096 * 4096 * 8 * 4, _nifti1_header((4096, 4096, 8), np.float32)
                               .binaryblock + bytes(4)))
    return p


def nifti_gz_trailing(out: Path) -> Path:
    """A 0.5 MB .nii.gz whose header claims a small image (256 x 256 x 8) but whose
    stream inflates to 0.5 GB: only the claimed bytes may be read."""
    p = out / "trailing.nii.gz"
    p.write_bytes(_zero_chunks("gzip", 2**29, _nifti1_header((256, 256, 8), np.float32).binaryblock + bytes(4)))
    return p


def nifti_gz_extension(out: Path) -> Path:
    """A .nii.gz whose one header extension claims 2 GB (nibabel reads what each
    extension claims) over a 0.5 GB zero stream."""
    hdr = _nifti1_header((8, 8, 2), np.int16, vox_offset=352 + 16)
    ext = np.array([2**31 - 16, 0], "<i4").tobytes() + bytes(8)
    p = out / "extension.nii.gz"
    p.write_bytes(_zero_chunks("gzip", 2**29, hdr.binaryblock + b"\x01\0\0\0" + ext))
    return p


def nifti_gz_at_the_cap(out: Path) -> Path:
    """The largest accepted image: one float64 slice of io.MAX_VOXELS zeros (4096 x 4096
    by default) in 0.13 MB of gzip. Accepted, read and searched: the worst any small
    file may legitimately cost."""
    import math

    side = math.isqrt(io.MAX_VOXELS)
    p = out / "at-cap.nii.gz"
    p.write_bytes(_zero_chunks("gzip", side * side * 8, _nifti1_header((side, side, 1)).binaryblock + bytes(4)))
    return p


# ----------------------------------------------------------------- NRRD
def _nrrd_header(sizes, encoding, type_="float"):
    return (
        "NRRD0004\n"
        f"type: {type_}\ndimension: {len(sizes)}\nspace: left-posterior-superior\n"
        f"sizes: {' '.join(map(str, sizes))}\n"
        "space directions: (0.5,0,0) (0,0.5,0) (0,0,3)\nspace origin: (0,0,0)\n"
        f"endian: little\nencoding: {encoding}\n\n"
    ).encode()


def nrrd_gzip_trailing(out: Path) -> Path:
    """An NRRD claiming 64 x 64 x 4 floats whose gzip payload inflates to 0.5 GB
    (pynrrd would inflate all of it)."""
    p = out / "trailing.nrrd"
    p.write_bytes(_nrrd_header((64, 64, 4), "gzip") + _zero_chunks("gzip", 2**29))
    return p


def nrrd_gzip_over_cap(out: Path) -> Path:
    """An NRRD claiming 2048 x 2048 x 16 floats (over the voxel cap) in 0.25 MB of gzip."""
    p = out / "over-cap.nrrd"
    p.write_bytes(_nrrd_header((2048, 2048, 16), "gzip") + _zero_chunks("gzip", 2048 * 2048 * 16 * 4))
    return p


def nrrd_claiming_huge(out: Path) -> Path:
    """A raw NRRD claiming 30000 x 30000 x 30 floats with 1 MB of data."""
    p = out / "claim.nrrd"
    p.write_bytes(_nrrd_header((30000, 30000, 30), "raw") + bytes(2**20))
    return p


def nrrd_raw_short(out: Path) -> Path:
    """A raw NRRD claiming 2048 x 2048 x 4 floats (64 MB, under the cap), holding 1 MB."""
    p = out / "short.nrrd"
    p.write_bytes(_nrrd_header((2048, 2048, 4), "raw") + bytes(2**20))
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


def dicom_deflated(out: Path, side=16384, name="deflated.dcm") -> Path:
    """A deflated-transfer-syntax DICOM of side x side 16-bit zero pixels: 0.5 GB of
    dataset from 0.5 MB (pydicom inflates it whole, even to read the header)."""
    import pydicom
    from pydicom.filebase import DicomBytesIO
    from pydicom.filewriter import write_dataset, write_file_meta_info
    from pydicom.uid import DeflatedExplicitVRLittleEndian

    ds = _mr_dataset(side, side)
    del ds.PixelData
    body = DicomBytesIO()
    body.is_little_endian, body.is_implicit_VR = True, False
    write_dataset(body, ds)
    n = side * side * 2
    pixel_header = b"\xe0\x7f\x10\x00OW\0\0" + n.to_bytes(4, "little")  # (7FE0,0010) OW, length n
    head = DicomBytesIO()
    head.write(bytes(128) + b"DICM")
    meta = ds.file_meta
    meta.TransferSyntaxUID = DeflatedExplicitVRLittleEndian
    write_file_meta_info(head, meta, enforce_standard=True)
    p = out / name
    p.write_bytes(head.getvalue() + _zero_chunks("deflate", n, body.getvalue() + pixel_header))
    assert pydicom.filereader.read_file_meta_info(p).TransferSyntaxUID == DeflatedExplicitVRLittleEndian
    return p


def dicom_claiming_huge(out: Path) -> Path:
    """An uncompressed DICOM whose header claims 65535 x 65535 x 1000 frames, 1 MB of pixels."""
    p = out / "claim.dcm"
    _mr_dataset(65535, 65535, bytes(2**20), frames=1000).save_as(p, enforce_file_format=True)
    return p


# ----------------------------------------------------------------- the catalogue
BOMBS = {
    # name: (maker, exit code, words the message must hold)
    "nifti-gz-1KB-claims-32767^2-float64": (nifti_gz_claiming_huge, 2, "claims 1,073,676,289 voxels"),
    "nifti-1MB-claims-32767^2-float64": (nifti_claiming_huge, 2, "claims 1,073,676,289 voxels"),
    "nifti2-claims-100000^2": (nifti2_claiming_huge, 2, "claims 10,000,000,000 voxels"),
    "nifti-gz-0.5MB-inflates-0.5GB-as-claimed": (nifti_gz_over_cap, 2, "claims 134,217,728 voxels"),
    "nifti-gz-0.5MB-inflates-0.5GB-small-claim": (nifti_gz_trailing, 1, "no frame found"),
    "nifti-gz-extension-claims-2GB": (nifti_gz_extension, 2, "extension at byte 352 claims 2,147,483,632 bytes"),
    "nifti-gz-0.13MB-at-the-cap-accepted": (nifti_gz_at_the_cap, 1, "no frame found: searched 1 slice(s)"),
    "nrrd-gzip-inflates-0.5GB-small-claim": (nrrd_gzip_trailing, 1, "no frame found"),
    "nrrd-gzip-claims-over-cap": (nrrd_gzip_over_cap, 2, "claims 67,108,864 voxels"),
    "nrrd-raw-claims-27e9": (nrrd_claiming_huge, 2, "claims 27,000,000,000 voxels"),
    "nrrd-raw-claims-more-than-file": (nrrd_raw_short, 2, "but the file holds 1,048,576"),
    "dicom-deflated-16384^2": (dicom_deflated, 2, "the deflated dataset inflates to more than"),
    "dicom-claims-65535^2x1000": (dicom_claiming_huge, 2, "claims 4,294,836,225,000 voxels"),
}


@pytest.mark.parametrize("case", list(BOMBS), ids=list(BOMBS))
def test_bomb_is_refused_within_memory_and_time(tmp_path, case):
    maker, code, words = BOMBS[case]
    path = maker(tmp_path)
    assert path.stat().st_size < 10 * 2**20
    r = run_measured(tmp_path, "localize", path)
    text = r["stdout"] + r["stderr"]
    assert r["rc"] == code, text
    assert words in text, text
    assert "unexpected" not in text and "MemoryError" not in text and "Traceback" not in text
    if code == 2:
        assert r["stderr"].startswith(f"zframe: error: {path}")
        if "voxels" in words:  # a refusal by the voxel cap says how to raise it
            assert "ZFRAME_MAX_VOXELS" in r["stderr"]
    assert r["maxrss_mb"] < MAX_PEAK_MB, f"{case}: peak {r['maxrss_mb']:.0f} MB"
    assert r["cpu_s"] < MAX_CPU_S, f"{case}: {r['cpu_s']:.1f} s CPU"
    print(f"{case}: {path.stat().st_size / 1e6:.3f} MB file, exit {r['rc']}, peak {r['maxrss_mb']:.0f} MB, "
          f"{r['cpu_s']:.2f} s CPU")


def test_deflate_bomb_in_a_folder_is_an_unreadable_file(tmp_path):
    d = tmp_path / "series"
    d.mkdir()
    dicom_deflated(d, name="IM0001.dcm")
    r = run_measured(tmp_path, "localize", d)
    assert r["rc"] == 2
    assert "no DICOM images found (1 unreadable DICOM file(s) (IM0001.dcm))" in r["stderr"]
    assert "inflates to more than" in r["stderr"]
    assert r["maxrss_mb"] < MAX_PEAK_MB and r["cpu_s"] < MAX_CPU_S


def test_series_of_small_compressed_files_over_the_cap_is_refused_before_decoding(tmp_path):
    """40 RLE files of 1024 x 1024 zeros (each a few KB) claim 42 M voxels together; the
    claim of the whole series is checked from the headers (a lowered cap keeps it cheap)."""
    from pydicom.uid import RLELossless, generate_uid

    d = tmp_path / "rle"
    d.mkdir()
    one = _mr_dataset(1024, 1024, np.zeros((1024, 1024), np.uint16).tobytes())
    one.compress(RLELossless)
    for i in range(40):
        one.SOPInstanceUID = one.file_meta.MediaStorageSOPInstanceUID = generate_uid(entropy_srcs=["rle", str(i)])
        one.ImagePositionPatient = ["0", "0", str(3 * i)]
        one.save_as(d / f"IM{i:04d}.dcm", enforce_file_format=True)
    assert sum(f.stat().st_size for f in d.iterdir()) < 10 * 2**20
    r = run_measured(tmp_path, "localize", d, env={io.MAX_VOXELS_ENV: str(20 * 1024 * 1024)})
    assert r["rc"] == 2, r["stderr"]
    assert "the series (40 files of 1024 x 1024) claims 41,943,040 voxels, more than zframe's limit of " \
           "20,971,520" in r["stderr"]
    assert f"{io.MAX_VOXELS_ENV}=42000000" in r["stderr"]
    assert r["maxrss_mb"] < MAX_PEAK_MB and r["cpu_s"] < MAX_CPU_S


# ----------------------------------------------------------------- the bounded readers are exact
def _phantom_nrrd(path: Path, encoding: str):
    import nrrd

    ph = phantom.render(phantom.load_scenario("paper", rows=96, cols=96, n_slices=3, snr=None), 1)
    v = ph.volume
    a = v.affine_kji_to_lps
    header = {"space": "left-posterior-superior", "space directions": np.array([a[:3, 2], a[:3, 1], a[:3, 0]]),
              "space origin": a[:3, 3], "encoding": encoding}
    nrrd.write(str(path), np.transpose(v.voxels, (2, 1, 0)), header, index_order="F")
    return v


@pytest.mark.parametrize("encoding", ["raw", "gzip", "bzip2", "ascii"])
def test_nrrd_encodings_read_exactly(tmp_path, encoding):
    v = _phantom_nrrd(tmp_path / f"p-{encoding}.nrrd", encoding)
    got = io.load(tmp_path / f"p-{encoding}.nrrd")
    assert got.shape == v.shape
    assert np.allclose(got.voxels, v.voxels, rtol=1e-6, atol=1e-6 * float(v.voxels.max()))
    assert np.allclose(got.origins_lps, v.origins_lps) and np.allclose(got.pixel_spacing_mm, v.pixel_spacing_mm)


def test_nrrd_truncated_gzip_says_so(tmp_path):
    p = tmp_path / "p.nrrd"
    _phantom_nrrd(p, "gzip")
    data = p.read_bytes()
    start = data.index(b"\n\n") + 2  # the gzip stream starts after the header's blank line
    p.write_bytes(data[: start + (len(data) - start) // 2])
    with pytest.raises(io.InputError, match="ends after .* of the 110,592 bytes the header claims"):
        io.load(p)


def test_multi_member_gzip_and_bzip2_streams_are_followed(tmp_path):
    """Concatenated gzip members are one gzip stream (RFC 1952); the bounded reader
    follows them, and bzip2 too."""
    payload = np.arange(50000, dtype="<f4").tobytes()
    for codec, compress in (("gzip", gzip.compress), ("bzip2", bz2.compress)):
        f = tmp_path / codec
        f.write_bytes(compress(payload[:70000]) + compress(payload[70000:]))
        with open(f, "rb") as fh:
            assert bytes(_inflate(fh, len(payload), codec, f)) == payload
        with open(f, "rb") as fh:
            assert bytes(_inflate(fh, 1000, codec, f)) == payload[:1000]


def test_voxel_cap_override_by_keyword_and_environment(tmp_path, monkeypatch):
    ph = phantom.render(phantom.load_scenario("paper", rows=64, cols=64, n_slices=3, snr=None), 2)
    d = tmp_path / "s"
    io.write_dicom_series(ph.volume, d, uid_seed=3)
    with pytest.raises(io.InputError, match=r"the series \(3 files of 64 x 64\) claims 12,288 voxels, more than "
                                            r"zframe's limit of 10,000"):
        io.load(d, max_voxels=10000)
    assert io.load(d, max_voxels=12288).shape == (3, 64, 64)
    monkeypatch.setenv(io.MAX_VOXELS_ENV, "12287")
    with pytest.raises(io.InputError, match="ZFRAME_MAX_VOXELS=13000"):
        io.load(d)
    assert io.load(d, max_voxels=20000).shape == (3, 64, 64)  # the keyword wins
    monkeypatch.setenv(io.MAX_VOXELS_ENV, "lots")
    with pytest.raises(io.InputError, match="ZFRAME_MAX_VOXELS='lots': must be a positive whole number"):
        io.load(d)
    monkeypatch.delenv(io.MAX_VOXELS_ENV)
    for bad, exc in ((0, ValueError), (-5, ValueError), (2.5, TypeError), (True, TypeError), ("9", TypeError)):
        with pytest.raises(exc, match="max_voxels"):
            io.load(d, max_voxels=bad)
