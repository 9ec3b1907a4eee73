"""Replay a recorded series image by image, in acquisition order: the offline twin of
the live stream (``zframe track SERIES --replay``).

A DICOM series of a moving frame holds repeated positions (the same slab scanned again
and again), which :func:`zframe.io.load` refuses on purpose (a volume has one image per
position). Here each instance is read on its own, with its own geometry, by
``zframe.io``'s own per-file reader and checks (``zframe.io.dicom``: bounded reads,
geometry tags, rescaling, a decoder hint for compressed data), and the instances are
ordered by their acquisition time:

1. ``AcquisitionDateTime``, else ``AcquisitionDate`` + ``AcquisitionTime``, else
   ``ContentDate`` + ``ContentTime`` (the first of these that every instance has; a
   time without a date is taken on one day);
2. then ``InstanceNumber``; then the file name.

``time_s`` is seconds since the first image (None when no instance has a time). Times
of day without dates that straddle midnight (a gap of more than 12 h) are taken across
it; when only some instances have dates, times of day are used for all. A multi-frame
(Enhanced MR) file gives its frames in frame order (repeated positions allowed), each
at the file's time plus its FrameAcquisitionDateTime after the first frame's. The images must share one
``FrameOfReferenceUID`` (positions in one frame of reference mean nothing in another: a
series in several is refused), and an instance stored twice (one SOPInstanceUID in two
files) is replayed once.

A NIfTI time series (4D, ``x y z t``) gives, for each volume ``t``, its slices in the
acquisition order the header states (``slice_code``: sequential or alternating,
increasing or decreasing; default, and with a warning for a code outside 0-6 or one
without a slice dimension in ``dim_info``, sequential increasing), at
``t * pixdim[4] + slice time`` (``slice_duration``; one that is not positive or does
not fit the slices within ``pixdim[4]`` is replaced, with a warning, by the slices
spread evenly over it). One volume is read at a time, so the voxel limit
(``zframe.io.MAX_VOXELS``) bounds a volume, not the series.
"""

from __future__ import annotations

import datetime as _dt
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from .images import SliceGeometry

__all__ = ["ReplayImage", "acquisition_order", "replay_images"]


@dataclass(frozen=True, eq=False)
class ReplayImage:
    """One image of a recorded series: pixels ``[row, col]``, placement, time (s), source."""

    pixels: np.ndarray
    geometry: SliceGeometry
    time_s: float | None
    source: str
    instance_number: int | None = None


def _tm_seconds(text) -> float | None:
    """DICOM TM (``HHMMSS.FFFFFF``, parts optional; ``HH:MM:SS`` in old files) -> seconds."""
    s = str(text or "").strip().replace(":", "")
    if not s:
        return None
    try:
        whole, _, frac = s.partition(".")
        hh = int(whole[0:2])
        mm = int(whole[2:4]) if len(whole) >= 4 else 0
        ss = int(whole[4:6]) if len(whole) >= 6 else 0
        return hh * 3600 + mm * 60 + ss + (float("0." + frac) if frac else 0.0)
    except ValueError:
        return None


def _da_days(text) -> float | None:
    s = str(text or "").strip().replace(".", "")
    if len(s) != 8:
        return None
    try:
        return float(_dt.date(int(s[:4]), int(s[4:6]), int(s[6:8])).toordinal())
    except ValueError:
        return None


def _dt_seconds(text) -> float | None:
    """DICOM DT (``YYYYMMDDHHMMSS.FFFFFF&ZZXX``) -> seconds (timezone ignored)."""
    s = str(text or "").strip()
    for sep in "+-":
        if sep in s[8:]:
            s = s[: 8 + s[8:].index(sep)]
    day = _da_days(s[:8])
    if day is None:
        return None
    tm = _tm_seconds(s[8:]) if len(s) > 8 else 0.0
    return None if tm is None else day * 86400.0 + tm


def _times(ds, dates: bool = True) -> dict:
    """Candidate acquisition times (s) of one header, by rule (``dates=False``: times of
    day only)."""
    out = {}
    v = _dt_seconds(ds.get("AcquisitionDateTime", "")) if "AcquisitionDateTime" in ds else None
    if v is not None:
        out["AcquisitionDateTime"] = v
    for date_kw, time_kw in (("AcquisitionDate", "AcquisitionTime"), ("ContentDate", "ContentTime")):
        t = _tm_seconds(ds.get(time_kw, "")) if time_kw in ds else None
        if t is not None:
            d = _da_days(ds.get(date_kw, "")) if (dates and date_kw in ds) else None
            out[time_kw] = t + (d * 86400.0 if d is not None else 0.0)
    return out


def acquisition_order(headers: list) -> tuple[list[int], list[float | None], str | None]:
    """Order of ``headers`` (pydicom datasets) by acquisition time, then InstanceNumber.

    Returns the order (indices), the time (s since the first image, or None) of each
    header in that order, and the tag the times came from (None: no common time tag).
    """
    cands = [_times(ds) for ds in headers]
    rule = next((k for k in ("AcquisitionDateTime", "AcquisitionTime", "ContentTime")
                 if cands and all(k in c for c in cands)), None)
    inst = []
    for ds in headers:
        try:
            inst.append(int(ds.get("InstanceNumber")))
        except (TypeError, ValueError):
            inst.append(None)
    key = [((c[rule] if rule else 0.0), (n if n is not None else np.inf), i)
           for i, (c, n) in enumerate(zip(cands, inst))]
    dated = [_has_date(ds, rule) for ds in headers] if rule is not None else []
    if dated and any(dated) and not all(dated):  # dates on some only: times of day for all
        cands = [_times(ds, dates=False) for ds in headers]
        key = [(c[rule], (n if n is not None else np.inf), i) for i, (c, n) in enumerate(zip(cands, inst))]
        dated = [False]
    if dated and not any(dated):
        # Times of day without dates: a series that runs past midnight has its last
        # images at small times. The largest gap in the times of day (> 12 h) is where
        # the day ended: those before it are the next day's.
        times = sorted({c[rule] for c in cands})
        if len(times) > 1 and times[-1] - times[0] > _HALF_DAY_S:
            gaps = np.diff(times)
            j = int(np.argmax(gaps))
            if gaps[j] > _HALF_DAY_S:
                cut = times[j]
                for c in cands:
                    if c[rule] <= cut:
                        c[rule] += 86400.0
                key = [((c[rule] if rule else 0.0), (n if n is not None else np.inf), i)
                       for i, (c, n) in enumerate(zip(cands, inst))]
    order = sorted(range(len(headers)), key=lambda i: key[i])
    if rule is None:
        return order, [None] * len(order), None
    t0 = cands[order[0]][rule]
    return order, [cands[i][rule] - t0 for i in order], rule


#: Half a day, s: times of day (without dates) further apart than this in one series
#: are taken to straddle midnight.
_HALF_DAY_S = 43200.0


def _has_date(ds, rule: str) -> bool:
    if rule == "AcquisitionDateTime":
        return True
    kw = {"AcquisitionTime": "AcquisitionDate", "ContentTime": "ContentDate"}[rule]
    return _da_days(ds.get(kw, "")) is not None if kw in ds else False


def _geometry_of(volume, k: int) -> SliceGeometry:
    return SliceGeometry(volume.origins_lps[k], volume.row_dir, volume.col_dir, volume.pixel_spacing_mm,
                         volume.slice_thickness_mm)


def replay_images(path: str | os.PathLike, series: str | None = None, warnings: list | None = None,
                  nifti_transform: str | None = None) -> Iterator[ReplayImage]:
    """The images of a recorded series in acquisition order (module docstring).

    Parameters
    ----------
    path : path-like
        A DICOM folder (searched recursively) or file, or a NIfTI file (3D or 4D).
    series : str, optional
        SeriesInstanceUID when the folder holds several series.
    warnings : list, optional
        Receives what was skipped or assumed (unreadable files, no time tags).
    nifti_transform : {"sform", "qform"}, optional
        For a NIfTI whose sform and qform disagree: the one to use (as
        ``zframe.io.load(nifti_transform=)``); without it such a file is refused.

    Raises
    ------
    InputError
        Nothing to replay, several series without ``series``, an unusable image header
        (named by file and tag); raised before the first image is yielded for what the
        headers show.
    """
    from ..io._common import _as_path, _file_kind

    warnings = warnings if warnings is not None else []
    p = _as_path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file or folder")
    if p.is_file() and _file_kind(p) == "nifti":
        return _nifti_images(p, warnings, nifti_transform)
    if p.is_file() and _file_kind(p) == "nrrd":
        raise InputError(f"{p}: an NRRD file holds one volume; replay needs a DICOM series or a NIfTI time series")
    return _dicom_images(p, series, warnings, nifti_transform)


def _lone_nifti(folder: Path) -> Path | None:
    """The only NIfTI file directly in a folder (for a folder without DICOM images), else None."""
    from ..io._common import _file_kind

    try:
        niftis = [f for f in folder.iterdir() if f.is_file() and _file_kind(f) == "nifti"
                  and f.suffix.lower() != ".img"]
    except OSError:
        return None
    return niftis[0] if len(niftis) == 1 else None


def _one_stream(series: dict) -> list | None:
    """All series' instances as one stream, when they are one acquisition split into
    series (a scanner that starts a series per dynamic): one FrameOfReferenceUID, one
    ImageOrientationPatient, one matrix. Else None."""
    items = [it for v in series.values() for it in v]

    def key(ds):
        iop = tuple(round(float(x), 4) for x in (ds.get("ImageOrientationPatient") or [])) or None
        return (str(ds.get("FrameOfReferenceUID", "")), iop, ds.get("Rows"), ds.get("Columns"))

    keys = {key(ds) for _, ds in items}
    return items if len(keys) == 1 and next(iter(keys))[1] is not None else None


def _dicom_images(p: Path, series: str | None, warnings: list, nifti_transform: str | None = None
                  ) -> Iterator[ReplayImage]:
    from ..io._common import _VoxelBudget, _voxel_limit
    from ..io.dicom import MultipleSeriesError, _dcmread, _load_dicom_files, _scan_folder, _series_infos

    budget = _VoxelBudget(_voxel_limit(None))
    if p.is_dir():
        scan = _scan_folder(p, budget)
        nifti = None if scan.series else _lone_nifti(p)
        if nifti is not None:
            warnings.append(f"{p}: no DICOM images; replaying the NIfTI file {nifti.name}")
            return _nifti_images(nifti, warnings, nifti_transform)
        if not scan.series:
            what = f"{len(scan.non_dicom)} non-DICOM file(s)" if scan.non_dicom else "no DICOM image"
            raise InputError(f"{p}: no DICOM images found to replay ({what})")
        for f, why in scan.corrupt:
            warnings.append(f"skipped unreadable DICOM file {f} ({why})")
        if series is not None:
            if series not in scan.series:
                raise InputError(f"{p}: no series {series}; it holds {', '.join(sorted(scan.series))}")
            items = scan.series[series]
        elif len(scan.series) > 1:
            items = _one_stream(scan.series)
            if items is None:
                raise MultipleSeriesError(p, _series_infos(scan))
            warnings.append(f"{p}: replaying its {len(scan.series)} series together in acquisition order (one frame "
                            "of reference, one orientation and matrix: one stream split into series); pass "
                            "--series UID for one of them")
        else:
            items = next(iter(scan.series.values()))
    else:
        try:
            items = [(p, _dcmread(p, budget.max_bytes, stop_before_pixels=True))]
        except InputError:
            raise
        except Exception as exc:
            raise InputError(f"{p}: not a readable DICOM file ({exc})") from None
    _check_one_frame_of_reference(p, items, warnings)
    items = _one_per_instance(items, warnings)
    order, times, rule = acquisition_order([ds for _, ds in items])
    if rule is None and len(items) > 1:
        warnings.append(f"{p}: no acquisition time common to all {len(items)} images (AcquisitionDateTime, "
                        "AcquisitionTime, ContentTime); replayed by InstanceNumber, time_s unknown")

    def gen():
        for i, t in zip(order, times):
            f, ds = items[i]
            if "PerFrameFunctionalGroupsSequence" in ds and _int_or(ds.get("NumberOfFrames"), 1) > 1:
                # An Enhanced MR file of a real-time series: its frames in frame order (not
                # sorted by position), repeated positions allowed, each at its own time.
                try:
                    frames = _enhanced_file_frames(f, t, warnings)
                except InputError as exc:
                    if len(items) == 1:
                        raise
                    warnings.append(f"skipped {f}: {exc}")
                    continue
                yield from frames
                continue
            try:
                vol = _load_dicom_files([f], source=str(f), headers={f: ds})
            except InputError as exc:
                if len(items) == 1:
                    raise
                warnings.append(f"skipped {f}: {exc}")
                continue
            try:
                inst = int(ds.get("InstanceNumber"))
            except (TypeError, ValueError):
                inst = None
            for k in range(vol.n_slices):
                yield ReplayImage(vol.voxels[k], _geometry_of(vol, k), t, f"{f}" + (f" frame {k + 1}" if k else ""),
                                  inst)

    return gen()


def _int_or(value, default: int) -> int:
    try:
        return int(value)
    except (TypeError, ValueError):
        return default


def _enhanced_file_frames(f: Path, t: float | None, warnings: list) -> list:
    """The frames of one multi-frame (Enhanced) file as ReplayImages, in frame order, with
    ``zframe.io``'s own bounded read and per-frame checks. Each frame's time is ``t`` plus
    its FrameAcquisitionDateTime (Frame Content) after the first frame's, when every frame
    has one; else ``t``."""
    from ..io._common import _VoxelBudget, _voxel_limit
    from ..io.dicom import _dcmread, _enhanced_frames, _pixel_claim

    budget = _VoxelBudget(_voxel_limit(None))
    head = _dcmread(f, budget.max_bytes, stop_before_pixels=True)
    voxels, _, what = _pixel_claim(head, f)
    budget.claim(voxels, f, f"its header ({what})")
    try:
        ds = _dcmread(f, budget.limit * 8)
    except InputError:
        raise
    except Exception as exc:
        raise InputError(f"{f}: not a readable DICOM file ({exc})") from None
    frames, (row_dir, col_dir, spacing, _shape), thickness = _enhanced_frames(ds, f)
    if thickness is None:
        thickness = 1.0
        warnings.append(f"{f}: no SliceThickness in its functional groups; assuming 1 mm")
    stamps = []
    for group in ds.PerFrameFunctionalGroupsSequence:
        content = group.get("FrameContentSequence")
        text = content[0].get("FrameAcquisitionDateTime", "") if content else ""
        stamps.append(_dt_seconds(text) if text else None)
    if all(v is not None for v in stamps) and stamps:
        offsets = [v - stamps[0] for v in stamps]
        if any(b < a for a, b in zip(offsets, offsets[1:])):
            warnings.append(f"{f}: the frames' FrameAcquisitionDateTime (0018,9074) are not in frame order; "
                            "the frames are replayed in frame order at the file's time")
            offsets = [0.0] * len(stamps)
    else:
        offsets = [0.0] * len(stamps)
    inst = _int_or(ds.get("InstanceNumber"), None)
    out = []
    for k, ((origin, img), dt) in enumerate(zip(frames, offsets)):
        geo = SliceGeometry(origin, row_dir, col_dir, spacing, thickness)
        out.append(ReplayImage(np.asarray(img, np.float32), geo, None if t is None else t + dt,
                               f"{f} frame {k + 1}", inst))
    return out


def _one_per_instance(items: list, warnings: list) -> list:
    """Each SOPInstanceUID once: a file copied twice into the folder is one acquisition,
    not two images that agree (it would count twice toward settling). The first file (by
    path) is kept; the others are named in a warning."""
    seen: dict = {}
    out = []
    for f, ds in sorted(items, key=lambda it: str(it[0])):
        uid = str(ds.get("SOPInstanceUID", "") or "").strip()
        if uid and uid in seen:
            warnings.append(f"skipped {f}: the same SOPInstanceUID (0008,0018) {uid} as {seen[uid]} (one instance "
                            "stored twice); replayed once")
            continue
        if uid:
            seen[uid] = f
        out.append((f, ds))
    return out


def _check_one_frame_of_reference(p: Path, items: list, warnings: list) -> None:
    """Refuse a stream whose images lie in several frames of reference: positions in one
    mean nothing in another (the patient table or landmark was reset), so one track
    across them would carry a pose into a space it does not belong to."""
    groups: dict = {}
    for f, ds in items:
        groups.setdefault(str(ds.get("FrameOfReferenceUID", "") or "").strip(), []).append(f)
    named = {uid: fs for uid, fs in groups.items() if uid}
    if len(named) > 1:
        parts = "; ".join(f"{uid}: {len(fs)} image(s), e.g. {Path(fs[0]).name}" for uid, fs in sorted(named.items()))
        raise InputError(f"{p}: the images lie in {len(named)} frames of reference (FrameOfReferenceUID "
                         f"(0020,0052): {parts}); positions in one mean nothing in another, so one track "
                         "cannot follow the frame across them: replay the images of each frame of reference "
                         "on their own (one folder each)")
    if named and "" in groups:
        warnings.append(f"{p}: {len(groups[''])} image(s) have no FrameOfReferenceUID (0020,0052), e.g. "
                        f"{Path(groups[''][0]).name}; they are taken to share the others' "
                        f"({next(iter(named))})")


def _check_nifti_size(p: Path, hdr, magic: bytes, shape) -> None:
    """Refuse an uncompressed single-file NIfTI shorter than its header's data (a truncated
    file would fail only at the volume it lacks, after a part of the track)."""
    from ..io._common import _prod

    try:
        itemsize = hdr.get_data_dtype().itemsize
        offset = int(float(hdr["vox_offset"]))
    except Exception as exc:
        raise InputError(f"{p}: NIfTI datatype {int(hdr['datatype'])} or vox_offset cannot be read ({exc})") from None
    if magic not in (b"n+1", b"n+2"):
        return
    with open(p, "rb") as fh:
        if fh.read(2) == b"\x1f\x8b":
            return
    need = offset + _prod(shape) * itemsize
    if p.stat().st_size < need:
        raise InputError(f"{p}: the header claims {need:,} bytes (dim {' x '.join(map(str, shape))} of "
                         f"{hdr.get_data_dtype()} at offset {offset}) but the file holds {p.stat().st_size:,}: "
                         "truncated, or the header is wrong")


_SLICE_CODES = {0: "seq_inc", 1: "seq_inc", 2: "seq_dec", 3: "alt_inc", 4: "alt_dec", 5: "alt_inc2", 6: "alt_dec2"}


def slice_acquisition_order(n: int, code: int) -> list[int]:
    """Slice indices (0..n-1) in the order a NIfTI ``slice_code`` states.

    >>> slice_acquisition_order(5, 1), slice_acquisition_order(5, 3), slice_acquisition_order(5, 6)
    ([0, 1, 2, 3, 4], [0, 2, 4, 1, 3], [3, 1, 4, 2, 0])
    """
    name = _SLICE_CODES.get(int(code), "seq_inc")
    inc = list(range(n))
    if name == "seq_inc":
        return inc
    if name == "seq_dec":
        return inc[::-1]
    if name == "alt_inc":
        return inc[0::2] + inc[1::2]
    if name == "alt_dec":
        return (inc[::-1])[0::2] + (inc[::-1])[1::2]
    if name == "alt_inc2":
        return inc[1::2] + inc[0::2]
    return (inc[::-1])[1::2] + (inc[::-1])[0::2]


def _nifti_images(p: Path, warnings: list, nifti_transform: str | None = None) -> Iterator[ReplayImage]:
    """A 3D or 4D NIfTI, volume by volume, slices in the header's acquisition order."""
    import nibabel as nib

    from ..io._common import _VoxelBudget, _prod, _voxel_limit, _volume_from_ijk_affine
    from ..io.nifti import _check_nifti_extensions, _nifti_header, _nifti_world

    hdr, magic = _nifti_header(p)
    dim = [int(d) for d in hdr["dim"]]
    shape = dim[1:dim[0] + 1]
    if not 3 <= len(shape) <= 4 or any(d < 1 for d in shape):
        raise InputError(f"{p}: NIfTI dim {dim}: replay needs a 3D volume or a 4D (x, y, z, t) time series")
    budget = _VoxelBudget(_voxel_limit(None))
    # One volume is in memory at a time (they are read one by one), so the voxel limit
    # bounds a volume, not the whole series: a long time series is replayable.
    budget.claim(_prod(shape[:3]), p, f"the NIfTI header (dim {' x '.join(map(str, shape[:3]))} per volume)")
    _check_nifti_size(p, hdr, magic, shape)
    _check_nifti_extensions(p, 540 if magic in (b"n+2", b"ni2") else 348,
                            None if magic in (b"ni1", b"ni2") else int(float(hdr["vox_offset"])))
    affine_ras, extra = _nifti_world(p, hdr, nifti_transform)
    warnings.extend(extra)
    lps = np.diag([-1.0, -1.0, 1.0, 1.0]) @ affine_ras
    n_t = shape[3] if len(shape) == 4 else 1
    tr = float(hdr["pixdim"][4]) if n_t > 1 else 0.0
    unit = hdr.get_xyzt_units()[1]
    tr *= {"msec": 1e-3, "usec": 1e-6}.get(unit, 1.0)
    try:
        slice_dim = hdr.get_dim_info()[2]
    except Exception:
        slice_dim = None
    if slice_dim not in (None, 2):
        warnings.append(f"{p}: the NIfTI slice dimension is {slice_dim}; slices are taken along the third axis")
    code = int(hdr["slice_code"]) if slice_dim == 2 else 0
    if slice_dim is None and int(hdr["slice_code"]) != 0:
        warnings.append(f"{p}: the NIfTI slice_code is {int(hdr['slice_code'])} but dim_info names no slice "
                        "dimension, so it does not apply (nifti1.h); slices replayed in file order (sequential "
                        "increasing): set dim_info's slice dimension if the code is meant")
    if code not in _SLICE_CODES:
        warnings.append(f"{p}: the NIfTI slice_code {code} is none of nifti1.h's (0-6); slices replayed in file "
                        "order (sequential increasing), so their times may be wrong")
        code = 0
    duration = float(hdr["slice_duration"] or 0.0) * {"msec": 1e-3, "usec": 1e-6}.get(unit, 1.0)
    if n_t > 1 and not (np.isfinite(tr) and tr > 0):
        warnings.append(f"{p}: pixdim[4] (the time between volumes) is {hdr['pixdim'][4]}; time_s unknown")
        tr = float("nan")
    n_k = shape[2]
    if duration != 0.0 and not (np.isfinite(duration) and duration > 0
                                and (n_t == 1 or not np.isfinite(tr) or duration * n_k <= tr * (1 + 1e-6))):
        spread = tr / n_k if (n_t > 1 and np.isfinite(tr)) else 0.0
        warnings.append(f"{p}: the NIfTI slice_duration {hdr['slice_duration']} is not a time in which "
                        f"{n_k} slices fit within a volume's {hdr['pixdim'][4]} (pixdim[4]); the slices are "
                        f"taken {spread:g} s apart, spread over the volume's time")
        duration = spread
    ci, cj, ck = lps[:3, 0], lps[:3, 1], lps[:3, 2]
    flipped = float(ck @ np.cross(ci, cj)) < 0  # the Volume stores such slices in reverse
    img = nib.load(str(p), keep_file_open=True)  # (a .gz is then read on, not again from its start per volume)

    def gen():
        for t in range(n_t):
            try:
                data = np.asanyarray(img.dataobj[..., t] if n_t > 1 else img.dataobj, dtype=np.float32)
            except Exception as exc:
                raise InputError(f"{p}: volume {t} is not readable ({exc})") from None
            vol = _volume_from_ijk_affine(data, lps, f"{p}[t={t}]")
            n = vol.n_slices
            for j, k in enumerate(slice_acquisition_order(n, code)):  # k: the file's slice index
                ts = None if not np.isfinite(tr) else t * tr + j * duration
                kv = n - 1 - k if flipped else k
                yield ReplayImage(vol.voxels[kv], _geometry_of(vol, kv), ts, f"{p} volume {t} slice {k}")

    return gen()
