"""An independent renderer of Z-frame MR slices, for the hidden-check style tests.

Nothing here uses :mod:`zframe.phantom` or zframe's DICOM writer: the frame is read
from its model JSON (``phantoms/frames/NAME.json``: tube segments in frame mm and a
radius), each tube is a solid finite cylinder (flat caps) in frame space, and a slice
is a slab of ``thickness_mm`` (a rectangular profile) whose pixel value is the fraction
of the pixel's slab volume inside any tube, found by supersampling (``ss`` x ``ss``
points per pixel in plane, ``depth_samples`` planes through the slab), only in a window
around where each tube's axis crosses each sample plane (a tube nearly parallel to the
plane gets the whole image). Then its own imaging chain: a Gaussian PSF of
``psf_fwhm_mm`` (scipy.ndimage), a smooth multiplicative coil field (a tilted plane plus
a radial fall-off), Rician noise (the magnitude of complex Gaussian noise, sigma =
signal / snr) and 12-bit storage with a rescale slope.

Conventions are DICOM's: the slice's ``row_dir`` is the LPS direction of increasing
column index, ``col_dir`` of increasing row index, ``origin`` the LPS centre of pixel
(0, 0); poses map frame mm to LPS mm as a 4x4 matrix.

:func:`write_series` writes one MR Image Storage file per image with pydicom directly
(DS strings formatted here to at most 16 characters), with AcquisitionDate/Time,
ContentTime and InstanceNumber in the order given; :func:`write_enhanced` writes them
as one Enhanced MR object (frames in that order, each with its FrameAcquisitionDateTime).
"""

from __future__ import annotations

import datetime as _dt
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FRAMES = Path(__file__).resolve().parents[1] / "phantoms" / "frames"


# ---------------------------------------------------------------------- geometry


def frame_tubes(name: str):
    """(starts (n, 3), ends (n, 3), radius mm) of a shipped frame model, frame mm."""
    spec = json.loads((FRAMES / f"{name}.json").read_text())
    starts = np.array([t["start"] for t in spec["tubes"]], float)
    ends = np.array([t["end"] for t in spec["tubes"]], float)
    return starts, ends, float(spec["tube_radius_mm"])


def rotation(axis, deg: float) -> np.ndarray:
    """3x3 rotation by ``deg`` degrees about ``axis`` (Rodrigues)."""
    a = np.asarray(axis, float)
    a = a / np.linalg.norm(a)
    th = np.radians(deg)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * (k @ k)


def pose(rot: np.ndarray, trans) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = trans
    return m


def random_pose(rng, max_tilt_deg=10.0, turn_deg=15.0, offset_mm=(5.0, 5.0, 3.0), centre=(0.0, 0.0, 0.0)):
    """A frame -> LPS pose: frame +z within ``max_tilt_deg`` of patient S, turned in plane
    by up to ``turn_deg``, its centre within ``offset_mm`` of ``centre`` (LPS)."""
    turn = rotation([0, 0, 1], rng.uniform(-turn_deg, turn_deg))
    tilt_axis = rng.normal(size=2)
    tilt = rotation([tilt_axis[0], tilt_axis[1], 0.0], rng.uniform(0, max_tilt_deg))
    t = np.asarray(centre, float) + rng.uniform(-1, 1, 3) * np.asarray(offset_mm, float)
    return pose(tilt @ turn, t)


@dataclass(frozen=True)
class Slice:
    """One slice's placement (LPS mm, DICOM conventions) and size."""

    origin: np.ndarray       # centre of pixel (0, 0)
    row_dir: np.ndarray      # direction of increasing column index
    col_dir: np.ndarray      # direction of increasing row index
    spacing: tuple           # (row spacing, column spacing) mm
    thickness_mm: float
    shape: tuple             # (rows, cols)

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.row_dir, self.col_dir)
        return n / np.linalg.norm(n)


def slab(centre_lps, normal, in_plane, n_slices: int, thickness_mm=3.0, gap_mm=0.0, shape=(256, 256),
         spacing=(0.5, 0.5)) -> list:
    """``n_slices`` parallel slices centred on ``centre_lps``: ``in_plane`` is the row
    direction (projected into the plane), the normal ``normal``; positions
    ``(k - (n-1)/2) * (thickness + gap)`` along it."""
    n = np.asarray(normal, float)
    n /= np.linalg.norm(n)
    r = np.asarray(in_plane, float)
    r = r - (r @ n) * n
    r /= np.linalg.norm(r)
    c = np.cross(n, r)  # row x col = normal
    out = []
    for k in range(n_slices):
        centre = np.asarray(centre_lps, float) + (k - (n_slices - 1) / 2.0) * (thickness_mm + gap_mm) * n
        origin = centre - r * spacing[1] * (shape[1] - 1) / 2.0 - c * spacing[0] * (shape[0] - 1) / 2.0
        out.append(Slice(origin, r, c, tuple(spacing), float(thickness_mm), tuple(shape)))
    return out


# ---------------------------------------------------------------------- rendering


def coverage(sl: Slice, frame_to_lps, tubes, ss: int = 4, depth_samples: int = 10) -> np.ndarray:
    """Fraction (0..1) of each pixel's slab volume inside a tube, (rows, cols)."""
    starts, ends, radius = tubes
    m = np.asarray(frame_to_lps, float)
    a0 = starts @ m[:3, :3].T + m[:3, 3]
    a1 = ends @ m[:3, :3].T + m[:3, 3]
    rows, cols = sl.shape
    sr, sc = sl.spacing
    n = sl.normal
    acc = np.zeros((rows, cols), float)
    sub = (np.arange(ss) + 0.5) / ss - 0.5
    depths = ((np.arange(depth_samples) + 0.5) / depth_samples - 0.5) * sl.thickness_mm
    for p0, p1 in zip(a0, a1):
        u = p1 - p0
        length = float(np.linalg.norm(u))
        u = u / length
        cos = abs(float(u @ n))
        for d in depths:
            plane_o = sl.origin + d * n
            if cos > 0.05:
                t_star = float((plane_o - p0) @ n) / float(u @ n)
                reach = radius * np.sqrt(max(1 - cos**2, 0.0)) / cos + radius
                if t_star + reach < 0 or t_star - reach > length:
                    continue
                x = p0 + t_star * u - plane_o
                cc, rr = x @ sl.row_dir / sc, x @ sl.col_dir / sr
                half = (radius / cos + 1.0)
                c_lo, c_hi = int(np.floor(cc - half / sc)), int(np.ceil(cc + half / sc))
                r_lo, r_hi = int(np.floor(rr - half / sr)), int(np.ceil(rr + half / sr))
                c_lo, r_lo = max(c_lo, 0), max(r_lo, 0)
                c_hi, r_hi = min(c_hi, cols - 1), min(r_hi, rows - 1)
                if c_lo > c_hi or r_lo > r_hi:
                    continue
            else:  # nearly in the plane: the box around the axis's projection
                h0, h1 = float((p0 - plane_o) @ n), float((p1 - plane_o) @ n)
                if min(h0, h1) > radius or max(h0, h1) < -radius:
                    continue
                ends = np.array([p0 - plane_o, p1 - plane_o])
                cc, rr = ends @ sl.row_dir / sc, ends @ sl.col_dir / sr
                pad = radius + 1.0
                c_lo, c_hi = max(int(np.floor(cc.min() - pad / sc)), 0), min(int(np.ceil(cc.max() + pad / sc)), cols - 1)
                r_lo, r_hi = max(int(np.floor(rr.min() - pad / sr)), 0), min(int(np.ceil(rr.max() + pad / sr)), rows - 1)
                if c_lo > c_hi or r_lo > r_hi:
                    continue
            ri = np.arange(r_lo, r_hi + 1)
            ci = np.arange(c_lo, c_hi + 1)
            rs = (ri[:, None] + sub[None, :]).reshape(-1)  # fine row coordinates
            cs = (ci[:, None] + sub[None, :]).reshape(-1)
            # points: plane_o + cs * sc * row_dir + rs * sr * col_dir, relative to p0
            base = plane_o - p0
            along_r = float(sl.col_dir @ u) * sr
            along_c = float(sl.row_dir @ u) * sc
            t = float(base @ u) + rs[:, None] * along_r + cs[None, :] * along_c
            # squared distance from the axis: |q|^2 - t^2, q = base + rs sr col + cs sc row
            qb = base
            q2 = (float(qb @ qb) + (rs[:, None] * sr) ** 2 + (cs[None, :] * sc) ** 2
                  + 2 * rs[:, None] * sr * float(qb @ sl.col_dir) + 2 * cs[None, :] * sc * float(qb @ sl.row_dir)
                  + 2 * rs[:, None] * cs[None, :] * sr * sc * float(sl.row_dir @ sl.col_dir))
            inside = ((q2 - t**2) <= radius**2) & (t >= 0) & (t <= length)
            frac = inside.reshape(len(ri), ss, len(ci), ss).mean(axis=(1, 3))
            acc[r_lo:r_hi + 1, c_lo:c_hi + 1] += frac / depth_samples
    return np.clip(acc, 0.0, 1.0)


def render_slice(sl: Slice, frame_to_lps, tubes, rng, signal=1000.0, snr=20.0, psf_fwhm_mm=0.7,
                 coil=0.12, ss: int = 4, depth_samples: int = 10) -> np.ndarray:
    """One slice's magnitude image (float, signal units)."""
    from scipy.ndimage import gaussian_filter

    img = signal * coverage(sl, frame_to_lps, tubes, ss, depth_samples)
    if psf_fwhm_mm:
        sigma = psf_fwhm_mm / 2.3548
        img = gaussian_filter(img, (sigma / sl.spacing[0], sigma / sl.spacing[1]), mode="constant")
    rows, cols = sl.shape
    y, x = np.mgrid[0:rows, 0:cols]
    y = (y - rows / 2) / rows
    x = (x - cols / 2) / cols
    field = 1.0 + coil * (0.8 * x - 0.5 * y) - coil * 0.6 * (x**2 + y**2)
    img = img * field
    sigma_n = signal / snr if snr else 0.0
    re = img + rng.normal(0.0, sigma_n, img.shape)
    im = rng.normal(0.0, sigma_n, img.shape)
    return np.hypot(re, im)


# ---------------------------------------------------------------------- sequences


def moving_sequence(frame: str, start_pose, phases, slices, rng, order="sequential", **render_kw):
    """Images of a frame that moves between images, in acquisition order.

    ``phases``: ``("still", n_images)`` or ``("step", shift_mm (3,), rotvec_deg (3,))`` (a
    rotation about the frame's centre, extrinsic axis-angle in LPS). Slices are visited
    in ``order`` (sequential or interleaved), cyclically. Returns a list of
    ``(pixels, Slice, frame_to_lps)`` and the indices of the first image after each step.
    """
    tubes = frame_tubes(frame)
    m = np.asarray(start_pose, float).copy()
    idx = list(range(len(slices)))
    if order == "interleaved":
        idx = idx[0::2] + idx[1::2]
    images, steps = [], []
    for ph in phases:
        if ph[0] == "still":
            for _ in range(ph[1]):
                sl = slices[idx[len(images) % len(idx)]]
                images.append((render_slice(sl, m, tubes, rng, **render_kw), sl, m.copy()))
        else:
            shift, rv = np.asarray(ph[1], float), np.asarray(ph[2], float)
            ang = float(np.linalg.norm(rv))
            r = rotation(rv / ang, ang) if ang > 0 else np.eye(3)
            centre = m[:3, 3]
            new = np.eye(4)
            new[:3, :3] = r @ m[:3, :3]
            new[:3, 3] = centre + shift  # about the frame's own centre (frame origin)
            m = new
            steps.append(len(images))
    return images, steps


# ---------------------------------------------------------------------- DICOM


def _ds(x: float) -> str:
    for digits in range(14, 0, -1):
        s = f"{float(x):.{digits}g}"
        if len(s) <= 16:
            return s
    raise ValueError(x)


def write_series(images, out_dir, image_time_s=1.0, seed=0, start=None) -> list:
    """Write ``(pixels, Slice)`` pairs (or triples) as MR instances in the order given."""
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    start = start or _dt.datetime(2025, 3, 4, 10, 0, 0)
    ent = [f"independent-renderer-{seed}"]
    study, series, forref = (generate_uid(entropy_srcs=ent + [w]) for w in ("study", "series", "for"))
    paths = []
    for i, item in enumerate(images):
        pixels, sl = item[0], item[1]
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.4"
        meta.MediaStorageSOPInstanceUID = generate_uid(entropy_srcs=ent + ["sop", str(i)])
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        path = out / f"img_{i:04d}.dcm"
        ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
        ds.SOPClassUID = meta.MediaStorageSOPClassUID
        ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
        ds.StudyInstanceUID, ds.SeriesInstanceUID, ds.FrameOfReferenceUID = study, series, forref
        ds.Modality = "MR"
        ds.PatientName, ds.PatientID = "INDEPENDENT^RENDER", "IR0001"
        when = start + _dt.timedelta(seconds=i * image_time_s)
        ds.StudyDate = ds.SeriesDate = ds.AcquisitionDate = ds.ContentDate = when.strftime("%Y%m%d")
        ds.AcquisitionTime = ds.ContentTime = when.strftime("%H%M%S.%f")
        ds.SeriesNumber, ds.InstanceNumber = 7, i + 1
        ds.ImagePositionPatient = [_ds(v) for v in sl.origin]
        ds.ImageOrientationPatient = [_ds(v) for v in list(sl.row_dir) + list(sl.col_dir)]
        ds.PixelSpacing = [_ds(v) for v in sl.spacing]
        ds.SliceThickness = _ds(sl.thickness_mm)
        ds.Rows, ds.Columns = sl.shape
        ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 12, 11, 0
        slope = max(float(np.max(pixels)), 1e-6) / 4095.0
        ds.RescaleSlope, ds.RescaleIntercept = _ds(slope), "0"
        stored = np.clip(np.rint(pixels / float(_ds(slope))), 0, 4095).astype(np.uint16)
        ds.PixelData = stored.tobytes()
        ds.save_as(str(path), enforce_file_format=True)
        paths.append(path)
    return paths


def volume_of(images):
    """A zframe Volume of parallel images ``(pixels, Slice)`` (for library calls), sorted by
    position along the normal; built from the geometry here, not a zframe loader."""
    from zframe.volume import Volume

    n = images[0][1].normal
    order = sorted(range(len(images)), key=lambda i: float(images[i][1].origin @ n))
    s0 = images[0][1]
    return Volume(np.stack([images[i][0] for i in order]).astype(np.float32),
                  np.array([images[i][1].origin for i in order]), s0.row_dir, s0.col_dir, s0.spacing,
                  s0.thickness_mm, source="<independent renderer>")


def write_enhanced(images, path, image_time_s=1.0, seed=0, start=None) -> Path:
    """Write ``(pixels, Slice, ...)`` items as ONE Enhanced MR Image Storage file (a
    real-time series in one object), frames in the order given, each with its own Plane
    Position and FrameAcquisitionDateTime; orientation and pixel measures shared (the
    slices must share them)."""
    from pydicom.dataset import Dataset, FileDataset, FileMetaDataset
    from pydicom.sequence import Sequence
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    path = Path(path)
    start = start or _dt.datetime(2025, 3, 4, 10, 0, 0)
    ent = [f"independent-renderer-enhanced-{seed}"]
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.4.1"
    meta.MediaStorageSOPInstanceUID = generate_uid(entropy_srcs=ent + ["sop"])
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID, ds.SOPInstanceUID = meta.MediaStorageSOPClassUID, meta.MediaStorageSOPInstanceUID
    ds.StudyInstanceUID, ds.SeriesInstanceUID, ds.FrameOfReferenceUID = (
        generate_uid(entropy_srcs=ent + [w]) for w in ("study", "series", "for"))
    ds.Modality, ds.PatientName, ds.PatientID = "MR", "INDEPENDENT^RENDER", "IR0001"
    ds.AcquisitionDateTime = start.strftime("%Y%m%d%H%M%S.%f")
    ds.InstanceNumber = 1
    s0 = images[0][1]
    ds.Rows, ds.Columns = s0.shape
    ds.NumberOfFrames = len(images)
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 12, 11, 0
    slope = max(float(max(np.max(it[0]) for it in images)), 1e-6) / 4095.0
    shared = Dataset()
    orient = Dataset()
    orient.ImageOrientationPatient = [_ds(v) for v in list(s0.row_dir) + list(s0.col_dir)]
    shared.PlaneOrientationSequence = Sequence([orient])
    measures = Dataset()
    measures.PixelSpacing = [_ds(v) for v in s0.spacing]
    measures.SliceThickness = _ds(s0.thickness_mm)
    shared.PixelMeasuresSequence = Sequence([measures])
    value = Dataset()
    value.RescaleIntercept, value.RescaleSlope, value.RescaleType = "0", _ds(slope), "US"
    shared.PixelValueTransformationSequence = Sequence([value])
    ds.SharedFunctionalGroupsSequence = Sequence([shared])
    per = []
    for i, item in enumerate(images):
        group = Dataset()
        position = Dataset()
        position.ImagePositionPatient = [_ds(v) for v in item[1].origin]
        group.PlanePositionSequence = Sequence([position])
        content = Dataset()
        content.FrameAcquisitionDateTime = (start + _dt.timedelta(seconds=i * image_time_s)).strftime("%Y%m%d%H%M%S.%f")
        group.FrameContentSequence = Sequence([content])
        per.append(group)
    ds.PerFrameFunctionalGroupsSequence = Sequence(per)
    stored = [np.clip(np.rint(it[0] / float(_ds(slope))), 0, 4095).astype(np.uint16) for it in images]
    ds.PixelData = np.stack(stored).tobytes()
    ds.save_as(str(path), enforce_file_format=True)
    return path
