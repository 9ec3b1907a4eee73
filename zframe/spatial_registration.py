"""The pose as a DICOM Spatial Registration object (SOP class 1.2.840.10008.5.1.4.1.1.66.1),
and back.

Which way the matrix maps (the one thing a reader must get right)
-----------------------------------------------------------------
The object's ``FrameOfReferenceTransformationMatrix`` (3006,00C6) maps **scan patient
LPS** (mm, the scan's own ``FrameOfReferenceUID``) **to Z-frame frame coordinates** (mm,
the frame model's coordinates, :mod:`zframe.geometry`)::

    [x_frame, y_frame, z_frame, 1]^T = M @ [x_lps, y_lps, z_lps, 1]^T,  M = lps_to_frame

It is the *inverse* of zframe's pose (``frame_to_lps``, what ``--txt`` and ``--json``
hold). :func:`load_registration` inverts it back, so ``load_registration(f).frame_to_lps``
is the pose again.

What that rests on (DICOM PS3.3 2024-2025 editions, PS3.17 Annex O; looked up, not
remembered):

- PS3.3 C.20.2 (Spatial Registration Module), Registration Sequence (0070,0308): "Each
  Item defines a spatial registration of the images referenced in that Item to the
  Registered RCS established by this SOP Instance"; its Frame of Reference UID
  (0020,0052) "identifies the Frame of Reference of the referenced data"; Matrix
  Sequence (0070,030A): "registers the Source RCS/images to the Registered RCS".
- PS3.3 C.20.2.1.1: the matrix A_M_B "describes how to transform a point (Bx, By, Bz)
  with respect to RCS_B into (Ax, Ay, Az) with respect to RCS_A", elements in row-major
  order; RIGID means rotation and translation only (orthonormal).
- PS3.17 O.1: "The coordinate system of the referenced data is the Source RCS. The
  coordinate system established by the SOP instance is the Registered RCS"; O.3: "Each
  Registration specifies a transformation from the RCS of the Referenced Image Set, to
  the RCS of this Spatial Registration instance ... identified by the Frame of Reference
  UID (0020,0052)".

So the object's own (top-level) Frame of Reference UID is the **Z-frame's** (the
Registered RCS, B -> A with A = frame), the Registration Sequence item carries the
**scan's** Frame of Reference UID and its images (the Source RCS), and the matrix is
``lps_to_frame``. ``tests/test_spatial_registration.py`` checks this on a point worked
out by hand, read back by pydicom, DCMTK's ``dcmdump`` and Orthanc.

The object (PS3.3 A.39.1, Spatial Registration IOD; every mandatory module)
---------------------------------------------------------------------------
- Patient (C.7.1.1), General Study (C.7.2.1): copied from the scan, so the object files
  into the scan's study. A scan without Study / Series / SOP Instance UIDs is refused.
- General Series (C.7.3.1) + Spatial Registration Series (C.20.1): Modality ``REG``; the
  Series Instance UID is derived from the scan's series and the Z-frame frame of
  reference, so every registration of one scan lands in one REG series.
- Frame of Reference (C.7.4.1): the Z-frame's UID (below); Position Reference Indicator
  empty (Type 2).
- General Equipment (C.7.5.1): zframe and its version (what made the object).
- Spatial Registration (C.20.2): Content Date/Time, Content Identification (Instance
  Number 1, Content Label ``ZFRAME_POSE``, Content Description with the quality in
  words, Content Creator's Name empty); one Registration Sequence item (the scan's
  Frame of Reference UID and every image loaded, Referenced Image Sequence) with one
  Matrix Registration item: Registration Type Code (125022, DCM, "Fiducial Alignment")
  from CID 7100, a comment saying the direction, and one RIGID matrix.
- Common Instance Reference (C.12.2): Referenced Series Sequence (the scan's series and
  its instances).
- SOP Common (C.12.1): SOP Class / Instance UIDs (a new random ``2.25.`` UUID UID per
  object, PS3.5 B.2), creation date/time, the scan's Specific Character Set.

The Z-frame frame of reference
------------------------------
:func:`frame_of_reference_uid`: ``2.25.<UUID>`` (PS3.5 B.2, UUID-derived, no registered
root needed) with a name-based UUID (version 5, SHA-1) of the model's **tube axes**
(names, start and end points rounded to 1e-6 mm), so one frame model has one UID on
every machine and every run, the way an atlas has a well-known frame of reference: scans
of one procedure registered to it can be chained through the frame. A changed geometry
(a calibrated model) gets another UID. Scans of *different* sessions share it too, so a
viewer could chain those as well, which is only right if the frame stayed put relative
to the patient: give a UID per mounting (``--sro-frame-uid``, e.g. one
``pydicom.uid.generate_uid()`` per procedure) when that matters.

Where the pose's quality is kept, and why there
-----------------------------------------------
The Spatial Registration IOD has no attribute for a registration's error or its
acceptance. So:

- for people, in standard free text every viewer shows: Content Description (0070,0081)
  (verdict, residual RMS, TRE 95 % bound; LO, 64 characters) and Frame of Reference
  Transformation Comment (3006,00C8) (the direction);
- for programs, typed values in a private block (PS3.5 7.8.1), group 0x0071, reserved by
  the Private Creator (0071,00xx) = :data:`PRIVATE_CREATOR`; readers find the block by
  that creator text at whatever element it was placed (:data:`PRIVATE_ELEMENTS` lists
  what each element holds). Typed FD values survive storage unchanged (Orthanc keeps
  private elements); an archive that strips private data still has the text.

An object is only written for a pose that passed its checks (``verdict ok``): a viewer
applies a registration whatever a private element says, so a failed pose never becomes
one.

Precision: 16-character DS, and an exact copy
---------------------------------------------
DS values are at most 16 characters (pydicom writes longer ones unchecked, so they are
formatted here with :func:`pydicom.valuerep.format_number_as_ds`, which keeps as many
digits as fit). That leaves at least 13 significant digits for a rotation element
(error <= 5e-14) and 10 decimals for a translation under 10 m (<= 5e-11 mm); inverting
it back to ``frame_to_lps`` adds at most ``3 * 5e-14 * |t|``. The worst case is thus
about 2e-10 mm at 1 m and 1.5e-9 mm at 10 m (the largest slice position zframe
accepts): DS alone is guaranteed to round-trip to better than 1e-9 within about 6 m of
the patient origin, which covers any scanner; measured, 100 random poses at 10 m came
back within 4.5e-10 (60 poses within 2 m: 6.5e-11, ``tests/test_spatial_registration.py``).
The pose ``frame_to_lps`` is also stored as 16 float64 (FD) values in the private
block: :func:`load_registration` uses that copy (to float64 rounding, about 1e-15, once
:class:`~zframe.transform.RigidTransform` has re-orthonormalized it) only when it
agrees with the standard matrix to :data:`COPY_AGREEMENT`, so an object edited in one
place and not the other is refused, and says which it used
(``SpatialRegistration.exact``).
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import math
import os
import re
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .transform import RigidTransform

__all__ = [
    "COPY_AGREEMENT",
    "PRIVATE_CREATOR",
    "PRIVATE_ELEMENTS",
    "PRIVATE_GROUP",
    "SPATIAL_REGISTRATION_STORAGE",
    "RegistrationQuality",
    "SeriesReference",
    "SpatialRegistration",
    "check_frame_uid",
    "frame_geometry_sha256",
    "frame_of_reference_uid",
    "load_registration",
    "registration_bytes",
    "registration_dataset",
    "registration_from_localization",
    "series_reference",
]

#: SOP Class UID of Spatial Registration Storage (PS3.4 B.5).
SPATIAL_REGISTRATION_STORAGE = "1.2.840.10008.5.1.4.1.1.66.1"
_MODALITY = "REG"
_CONTENT_LABEL = "ZFRAME_POSE"
#: CID 7100 "RCS Registration Method": the pose is fitted to the frame's fiducial tubes.
_REGISTRATION_TYPE = ("125022", "DCM", "Fiducial Alignment")

#: Private group of zframe's block (odd, as PS3.5 7.8.1 requires).
PRIVATE_GROUP = 0x0071
#: Private Creator text reserving zframe's block; readers look the block up by it.
PRIVATE_CREATOR = "ZFRAME POSE 1"
#: Element offset in the block -> (VR, keyword, meaning).
PRIVATE_ELEMENTS = {
    0x01: ("LO", "verdict", "'ok': every quality check of the pose passed (only such poses are written)"),
    0x02: ("FD", "residual_rms_mm", "RMS in-plane residual of the fiducial centres kept, mm"),
    0x03: ("FD", "tre_95_mm", "95 % bound of the 3D error at the TRE target, mm (absent if not computed)"),
    0x04: ("FD", "tre_target_frame_mm", "the TRE target, frame coordinates x, y, z, mm"),
    0x05: ("LO", "zframe_version", "zframe version that computed the pose"),
    0x06: ("LO", "frame_model", "frame model name (zframe --frame)"),
    0x07: ("LO", "frame_geometry_sha256", "SHA-256 of the model's tube axes (what the frame UID is derived from)"),
    0x08: ("LO", "method", "pose solver (multi-slice, line-fit, single-image)"),
    0x09: ("FD", "frame_to_lps", "the pose frame -> LPS exactly, 16 float64 row-major: the INVERSE of (3006,00C6)"),
}
_OFFSET = {keyword: offset for offset, (_, keyword, _) in PRIVATE_ELEMENTS.items()}

#: Largest difference (mm for the translation, dimensionless for the rotation) between
#: the private exact pose and the one from the standard 16-character DS matrix for the
#: two to count as one: DS rounding is below 2e-9 (module docstring); 1e-6 leaves room
#: while any deliberate edit of either shows.
COPY_AGREEMENT = 1e-6

#: Tolerance (max |R^T R - I|) on the stored rotation: DS rounding leaves ~1e-13, a
#: matrix further off is not the RIGID transform it claims to be.
_RIGID_TOL = 1e-6

#: Largest Spatial Registration file read, bytes (on disk and once inflated, for a
#: deflated transfer syntax): 16 MiB. An object is a few kilobytes plus about 250 bytes
#: per referenced image, so 16 MiB holds tens of thousands of images; more is not a
#: registration, and reading it whole (pydicom inflates a deflated data set at once)
#: could take gigabytes.
MAX_REGISTRATION_BYTES = 16 * 2**20

# Namespace of the name-based UUIDs of Z-frame frames of reference and REG series: a
# fixed UUID derived once from a URL naming the idea (never change it: every UID moves).
_NAMESPACE = uuid.uuid5(uuid.NAMESPACE_URL, "https://github.com/zframe/zframe#frame-of-reference")


def _register_private_dictionary() -> None:
    """Tell pydicom the VRs of zframe's private elements, so that a file an archive
    re-encoded in implicit VR (no VRs in the file) still decodes them."""
    from pydicom.datadict import add_private_dict_entries

    add_private_dict_entries(PRIVATE_CREATOR, {
        (PRIVATE_GROUP << 16) | 0x1000 | offset: (vr, "1-n" if keyword in ("frame_to_lps", "tre_target_frame_mm")
                                                  else "1", meaning, "")
        for offset, (vr, keyword, meaning) in PRIVATE_ELEMENTS.items()})


# ============================================================================ identity
def frame_geometry_sha256(frame) -> str:
    """SHA-256 (hex) of a frame model's tube axes: names, start and end points (frame mm,
    rounded to 1e-6 mm). Radii, descriptions and calibration notes do not define
    coordinates and are left out.

    >>> from zframe.geometry import load_frame
    >>> len(frame_geometry_sha256(load_frame("z001")))
    64
    """
    return hashlib.sha256(_geometry_text(frame).encode("utf-8")).hexdigest()


def _geometry_text(frame) -> str:
    def coords(p) -> str:
        return ",".join(f"{float(v) + 0.0:.6f}" for v in p)  # + 0.0: -0.0 prints as 0.0

    return ";".join(f"{t.name}:{coords(t.start)}>{coords(t.end)}" for t in frame.tubes)


def frame_of_reference_uid(frame) -> str:
    """The Z-frame frame of reference UID of a frame model: ``2.25.`` and the integer of
    a version-5 UUID of its tube axes (PS3.5 B.2), the same for the same geometry on
    every machine (see the module docstring).

    >>> from zframe.geometry import load_frame
    >>> uid = frame_of_reference_uid(load_frame("z001"))
    >>> uid.startswith("2.25."), len(uid) <= 64, uid == frame_of_reference_uid(load_frame("z001"))
    (True, True, True)
    """
    return f"2.25.{uuid.uuid5(_NAMESPACE, 'frame:' + _geometry_text(frame)).int}"


_UID_RE = re.compile(r"^(0|[1-9][0-9]*)(\.(0|[1-9][0-9]*))+$")


def check_frame_uid(uid: str, what: str = "--sro-frame-uid") -> str:
    """``uid`` if it is a valid DICOM UID (PS3.5 9.1: digits and dots, no leading zeros,
    at most 64 characters), else :class:`InputError` saying so."""
    text = str(uid).strip()
    if not text or len(text) > 64 or not _UID_RE.match(text):
        raise InputError(f"{what} {uid!r} is not a DICOM UID (digits and dots, no component with a leading "
                         "zero, at most 64 characters), e.g. python -c 'import pydicom.uid; "
                         "print(pydicom.uid.generate_uid())'")
    return text


# ============================================================================ inputs
@dataclass(frozen=True)
class RegistrationQuality:
    """What the object says about the pose it holds (private block, see the module
    docstring). Values are ``None`` when the object does not hold them."""

    verdict: str
    residual_rms_mm: float | None
    tre_95_mm: float | None
    tre_target_frame_mm: tuple[float, float, float] | None
    zframe_version: str | None
    frame_model: str | None
    frame_geometry_sha256: str | None
    method: str | None


@dataclass(frozen=True)
class SeriesReference:
    """The scan a registration refers to, read from its DICOM headers.

    ``instances`` are ``(SOPClassUID, SOPInstanceUID)`` of every file of the loaded
    series, in slice order; ``header`` holds the Patient and General Study attributes
    copied into the object (keyword -> value, absent ones empty).
    """

    series_uid: str
    frame_of_reference_uid: str
    study_uid: str
    instances: tuple[tuple[str, str], ...]
    header: dict
    source: str


_COPIED = ("PatientName", "PatientID", "PatientBirthDate", "PatientSex", "StudyDate", "StudyTime",
           "ReferringPhysicianName", "StudyID", "AccessionNumber")
#: Read from the scan for the General Series module, not copied as they are.
_SERIES_KEYS = ("SeriesNumber", "Laterality")
#: The REG series number: the scan's plus this (so it sorts after the acquisitions in a
#: viewer), or this alone when the scan has none.
_SERIES_NUMBER_OFFSET = 1000


def series_reference(volume) -> SeriesReference:
    """The DICOM identity of the scan behind ``volume``: its Frame of Reference, study,
    series and every image loaded (headers read again, pixels not).

    Raises :class:`InputError` for a volume that did not come from DICOM files (NIfTI,
    NRRD, made in memory): a registration must name the scan's frame of reference and
    images, and those files have none, so there is nothing in an archive for it to refer
    to; likewise for DICOM without FrameOfReferenceUID (0020,0052) or UIDs, or files that
    changed since they were loaded.
    """
    import pydicom

    meta = volume.meta if isinstance(volume.meta, dict) else {}
    source = str(volume.source)
    fmt = meta.get("format")
    if fmt != "dicom" or not meta.get("files"):
        what = {"nifti": "a NIfTI file", "nrrd": "an NRRD file"}.get(fmt, "not read from DICOM files")
        raise InputError(
            f"{source}: is {what}: a DICOM Spatial Registration refers to the scan's DICOM Frame of Reference "
            "UID and its images, and this input has neither, so the object would point at nothing in the "
            "archive. Localize the DICOM series itself to write --sro")
    for_uid = str(meta.get("FrameOfReferenceUID") or "")
    if not for_uid:
        raise InputError(
            f"{source}: the images have no FrameOfReferenceUID (0020,0052): their patient coordinates belong "
            "to no DICOM frame of reference, so a Spatial Registration cannot say which space its matrix maps "
            "from; export the series with its Frame of Reference (MR images carry one) to write --sro")
    series_uid = str(meta.get("SeriesInstanceUID") or "")
    files, seen = [], set()
    for f in meta["files"]:
        if f not in seen:
            seen.add(f)
            files.append(f)
    instances, header, study_uid, charset = [], {}, "", None
    for f in files:
        try:
            ds = pydicom.dcmread(f, stop_before_pixels=True)
        except Exception as exc:
            raise InputError(f"{f}: cannot read its header again for the registration ({exc})") from None
        for keyword, want in (("SeriesInstanceUID", series_uid), ("FrameOfReferenceUID", for_uid)):
            got = str(ds.get(keyword, "") or "")
            if got != want:
                raise InputError(f"{f}: {keyword} is now {got or '(missing)'}, not {want or '(missing)'} as when "
                                 "it was loaded: the file changed; localize again")
        sop_class, sop_uid = str(ds.get("SOPClassUID", "") or ""), str(ds.get("SOPInstanceUID", "") or "")
        if not sop_class or not sop_uid:
            raise InputError(f"{f}: no SOPClassUID (0008,0016) / SOPInstanceUID (0008,0018): the registration "
                             "could not reference this image")
        instances.append((sop_class, sop_uid))
        if not header:
            study_uid = str(ds.get("StudyInstanceUID", "") or "")
            header = {k: ds.get(k, "") for k in _COPIED + _SERIES_KEYS}
            charset = ds.get("SpecificCharacterSet")
    if not series_uid or not study_uid:
        missing = "SeriesInstanceUID (0020,000E)" if not series_uid else "StudyInstanceUID (0020,000D)"
        raise InputError(f"{files[0]}: no {missing}: the registration could not be filed with the scan")
    if charset:
        header["SpecificCharacterSet"] = charset
    return SeriesReference(series_uid, for_uid, study_uid, tuple(instances), header, source)


# ============================================================================ writing
def _ds(value: float) -> str:
    """A DS value of at most 16 characters with as many digits as fit (-0 written as 0)."""
    from pydicom.valuerep import format_number_as_ds

    v = float(value) + 0.0
    if not math.isfinite(v):
        raise ValueError(f"cannot write {v} as a DICOM DS value")
    text = format_number_as_ds(v)
    if len(text) > 16:  # pragma: no cover - format_number_as_ds guarantees it
        raise ValueError(f"DS value {text!r} is longer than 16 characters")
    return text


def _series_number(scan_number) -> int:
    """The REG series' number (IS): the scan's SeriesNumber + :data:`_SERIES_NUMBER_OFFSET`."""
    try:
        n = int(scan_number)
    except (TypeError, ValueError):
        n = 0
    return _SERIES_NUMBER_OFFSET + n if 0 <= n < 2**31 - 1 - _SERIES_NUMBER_OFFSET else _SERIES_NUMBER_OFFSET


def _lo(text: str, limit: int = 64) -> str:
    """Text for an LO/SH value: printable ASCII without backslash, at most ``limit``."""
    clean = "".join(ch if 32 <= ord(ch) < 127 and ch != "\\" else "?" for ch in str(text))
    return clean[:limit].strip()


def _content_description(quality: RegistrationQuality) -> str:
    parts = [f"{quality.frame_model or 'Z-frame'} frame pose {quality.verdict}"]
    if quality.residual_rms_mm is not None:
        parts.append(f"RMS {quality.residual_rms_mm:.2f} mm")
    if quality.tre_95_mm is not None and quality.tre_target_frame_mm is not None:
        target = ",".join(f"{v:g}" for v in quality.tre_target_frame_mm)
        parts.append(f"TRE95 {quality.tre_95_mm:.2f} mm at {target}")
    return _lo(", ".join(parts))


def _now_local() -> _dt.datetime:
    return _dt.datetime.now().astimezone()


def registration_dataset(frame_to_lps: RigidTransform, series: SeriesReference, quality: RegistrationQuality,
                         frame_uid: str, *, now: _dt.datetime | None = None, sop_instance_uid: str | None = None):
    """The Spatial Registration object (a :class:`pydicom.Dataset` with file meta) for a
    pose ``frame_to_lps`` (frame mm -> scan LPS mm) of the scan ``series``.

    The stored matrix is ``frame_to_lps.inverse()``: scan LPS -> frame (the standard's
    Source RCS -> Registered RCS, module docstring). ``frame_uid`` is the Z-frame frame
    of reference (the object's own). Pure: the same arguments give the same dataset
    (``now`` and ``sop_instance_uid`` default to the clock and a new random UID).
    """
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.sequence import Sequence
    from pydicom.uid import ExplicitVRLittleEndian, PYDICOM_IMPLEMENTATION_UID

    from . import __version__

    if not isinstance(frame_to_lps, RigidTransform):
        raise TypeError(f"frame_to_lps must be a RigidTransform, got {type(frame_to_lps).__name__}")
    if quality.verdict != "ok":
        raise ValueError(f"a registration is written for an accepted pose only (verdict {quality.verdict!r})")
    frame_uid = check_frame_uid(frame_uid, "frame_uid")
    if frame_uid == series.frame_of_reference_uid:
        raise InputError(f"the Z-frame frame of reference UID {frame_uid} is the scan's own: the registration "
                         "would map a frame of reference to itself; give another --sro-frame-uid")
    now = now or _now_local()
    sop_uid = sop_instance_uid or f"2.25.{uuid.uuid4().int}"
    lps_to_frame = frame_to_lps.inverse().matrix

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = SPATIAL_REGISTRATION_STORAGE
    meta.MediaStorageSOPInstanceUID = sop_uid
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    meta.ImplementationClassUID = PYDICOM_IMPLEMENTATION_UID
    meta.ImplementationVersionName = _lo(f"ZFRAME_{__version__}", 16)

    ds = Dataset()
    ds.file_meta = meta
    header = dict(series.header)
    if header.get("SpecificCharacterSet"):
        ds.SpecificCharacterSet = header.pop("SpecificCharacterSet")
    # SOP Common
    ds.SOPClassUID = SPATIAL_REGISTRATION_STORAGE
    ds.SOPInstanceUID = sop_uid
    ds.InstanceCreationDate = now.strftime("%Y%m%d")
    ds.InstanceCreationTime = now.strftime("%H%M%S")
    offset = now.strftime("%z")
    if offset:
        ds.TimezoneOffsetFromUTC = offset
    # Patient, General Study: the scan's
    for keyword in _COPIED:
        setattr(ds, keyword, header.get(keyword, "") or "")
    ds.StudyInstanceUID = series.study_uid
    # General Series, Spatial Registration Series
    ds.Modality = _MODALITY
    ds.SeriesInstanceUID = f"2.25.{uuid.uuid5(_NAMESPACE, f'reg-series:{series.series_uid}:{frame_uid}').int}"
    ds.SeriesNumber = _series_number(header.get("SeriesNumber"))
    # Type 2C (required unless the body part is unpaired or the images say their own
    # laterality): the scan's R / L when its series says one, else empty ("unknown":
    # zframe does not know the anatomy; dciodvfy cannot tell an unpaired part either).
    ds.Laterality = str(header.get("Laterality", "") or "") if header.get("Laterality") in ("R", "L") else ""
    ds.SeriesDescription = "zframe pose: scan LPS to Z-frame"
    # Frame of Reference: the Z-frame's (the Registered RCS)
    ds.FrameOfReferenceUID = frame_uid
    ds.PositionReferenceIndicator = ""
    # General Equipment
    ds.Manufacturer = "zframe"
    ds.ManufacturerModelName = "zframe"
    ds.SoftwareVersions = _lo(__version__)
    # Spatial Registration
    ds.ContentDate = now.strftime("%Y%m%d")
    ds.ContentTime = now.strftime("%H%M%S")
    ds.InstanceNumber = 1
    ds.ContentLabel = _CONTENT_LABEL
    ds.ContentDescription = _content_description(quality)
    ds.ContentCreatorName = ""

    matrix = Dataset()
    matrix.FrameOfReferenceTransformationMatrixType = "RIGID"
    matrix.FrameOfReferenceTransformationMatrix = [_ds(v) for v in lps_to_frame.reshape(-1)]
    code = Dataset()
    code.CodeValue, code.CodingSchemeDesignator, code.CodeMeaning = _REGISTRATION_TYPE
    registration = Dataset()
    registration.FrameOfReferenceTransformationComment = _lo(
        f"maps scan LPS mm to {quality.frame_model or 'Z-frame'} frame mm (zframe)")
    registration.RegistrationTypeCodeSequence = Sequence([code])
    registration.MatrixSequence = Sequence([matrix])
    item = Dataset()
    item.FrameOfReferenceUID = series.frame_of_reference_uid
    item.ReferencedImageSequence = Sequence([_reference(c, i) for c, i in series.instances])
    item.MatrixRegistrationSequence = Sequence([registration])
    ds.RegistrationSequence = Sequence([item])
    # Common Instance Reference
    referenced = Dataset()
    referenced.SeriesInstanceUID = series.series_uid
    referenced.ReferencedInstanceSequence = Sequence([_reference(c, i) for c, i in series.instances])
    ds.ReferencedSeriesSequence = Sequence([referenced])
    # zframe's private block: the quality, typed
    block = ds.private_block(PRIVATE_GROUP, PRIVATE_CREATOR, create=True)
    values = {
        "verdict": quality.verdict,
        "residual_rms_mm": quality.residual_rms_mm,
        "tre_95_mm": quality.tre_95_mm,
        "tre_target_frame_mm": None if quality.tre_target_frame_mm is None else
        [float(v) for v in quality.tre_target_frame_mm],
        "zframe_version": __version__,
        "frame_model": None if quality.frame_model is None else _lo(quality.frame_model),
        "frame_geometry_sha256": quality.frame_geometry_sha256,
        "method": quality.method,
        "frame_to_lps": [float(v) for v in frame_to_lps.matrix.reshape(-1)],
    }
    for keyword, value in values.items():
        if value is None:
            continue
        offset = _OFFSET[keyword]
        vr = PRIVATE_ELEMENTS[offset][0]
        block.add_new(offset, vr, float(value) if vr == "FD" and np.isscalar(value) else value)
    return ds


def _reference(sop_class: str, sop_uid: str):
    from pydicom.dataset import Dataset

    ref = Dataset()
    ref.ReferencedSOPClassUID = sop_class
    ref.ReferencedSOPInstanceUID = sop_uid
    return ref


def registration_bytes(ds) -> bytes:
    """The dataset as a DICOM Part 10 file (preamble, file meta, explicit VR little endian)."""
    from io import BytesIO

    import pydicom

    buf = BytesIO()
    pydicom.dcmwrite(buf, ds, enforce_file_format=True)
    return buf.getvalue()


def registration_from_localization(volume, loc, frame_uid: str | None = None, *,
                                   series: SeriesReference | None = None, now=None):
    """The Spatial Registration object of an accepted localization of ``volume``
    (:func:`registration_dataset` with the scan's references and the pose's quality).

    ``frame_uid`` defaults to :func:`frame_of_reference_uid` of the localization's frame
    model. Raises ``ValueError`` for a localization that is not ok (no object is made
    for a pose that failed its checks) and :class:`InputError` for a scan a registration
    cannot refer to (:func:`series_reference`).
    """
    from . import __version__

    if not loc.ok or loc.pose is None:
        raise ValueError("a Spatial Registration is written for an accepted pose only (loc.ok is False)")
    series = series if series is not None else series_reference(volume)
    u = loc.uncertainty
    tre = getattr(u, "tre_95_mm", None)
    target = getattr(u, "target_frame_mm", None)
    quality = RegistrationQuality(
        verdict="ok",
        residual_rms_mm=None if loc.residual_rms_mm is None else float(loc.residual_rms_mm),
        tre_95_mm=None if tre is None or not np.isfinite(tre) else float(tre),
        tre_target_frame_mm=None if target is None else tuple(float(v) for v in np.asarray(target).reshape(3)),
        zframe_version=__version__,
        frame_model=loc.frame,
        frame_geometry_sha256=frame_geometry_sha256(loc.frame_model),
        method=loc.request.method,
    )
    uid = frame_uid if frame_uid is not None else frame_of_reference_uid(loc.frame_model)
    return registration_dataset(loc.pose, series, quality, uid, now=now)


# ============================================================================ reading
@dataclass(frozen=True)
class SpatialRegistration:
    """A Spatial Registration object read back by :func:`load_registration`.

    Attributes
    ----------
    frame_to_lps : RigidTransform
        The pose: Z-frame frame mm -> scan patient LPS mm (the inverse of the stored
        matrix), labelled ``source="frame"``, ``target="lps"``.
    lps_to_frame_matrix : (4, 4) ndarray
        The stored FrameOfReferenceTransformationMatrix as written (scan LPS -> frame).
    exact : bool
        True when ``frame_to_lps`` is the private float64 copy (to float64 rounding),
        False when it comes from the 16-character DS matrix alone (to better than 1e-9
        mm within 6 m of the patient origin, see the module docstring).
    frame_uid : str
        The Z-frame frame of reference (the object's own Frame of Reference UID).
    scan_frame_uid : str or None
        The scan's frame of reference (the Registration Sequence item's).
    series_uid : str or None
        The scan's Series Instance UID (Common Instance Reference).
    instances : tuple of (SOPClassUID, SOPInstanceUID)
        The images the registration names.
    quality : RegistrationQuality or None
        zframe's private block; None for an object zframe did not write.
    """

    path: str
    frame_to_lps: RigidTransform
    lps_to_frame_matrix: np.ndarray
    exact: bool
    frame_uid: str
    scan_frame_uid: str | None
    series_uid: str | None
    study_uid: str
    sop_instance_uid: str
    patient_id: str
    content_datetime: str
    instances: tuple[tuple[str, str], ...]
    quality: RegistrationQuality | None


def load_registration(path: str | os.PathLike) -> SpatialRegistration:
    """Read a Spatial Registration object (written by zframe or not) holding one rigid
    matrix from a scan's frame of reference to another: the pose ``frame_to_lps`` and
    what the object says about it.

    Raises :class:`InputError` naming the file and the attribute for anything else:
    not DICOM, another SOP class, several registrations or matrices, a non-RIGID or
    non-rigid matrix, or a zframe exact copy that disagrees with the standard matrix.
    """
    import pydicom

    _register_private_dictionary()
    from .io._common import MAX_HEADER_BYTES
    from .io.dicom import _dcmread, _NotDicom

    p = Path(path)
    try:
        size = p.stat().st_size
    except FileNotFoundError:
        raise InputError(f"{p}: no such file") from None
    except OSError as exc:
        raise InputError(f"{p}: cannot be read ({exc.strerror or exc})") from None
    if size > MAX_REGISTRATION_BYTES:
        raise InputError(f"{p}: {size:,} bytes, more than a Spatial Registration object holds "
                         f"({MAX_REGISTRATION_BYTES:,} at most): not read")
    try:
        # bounded: a deflated data set is measured (inflated in chunks, nothing kept)
        # before pydicom inflates it whole; the limit is MAX_REGISTRATION_BYTES
        ds = _dcmread(p, max(MAX_REGISTRATION_BYTES - MAX_HEADER_BYTES, 0))
    except FileNotFoundError:
        raise InputError(f"{p}: no such file") from None
    except _NotDicom:
        raise InputError(f"{p}: not a readable DICOM file (no 'DICM' preamble at byte 128)") from None
    except InputError as exc:
        if "inflates to more than" in str(exc):
            raise InputError(f"{p}: its deflated data set inflates to more than {MAX_REGISTRATION_BYTES:,} bytes, "
                             "more than a Spatial Registration object holds: refused before decoding (a "
                             "decompression bomb)") from None
        raise InputError(str(exc) if str(exc).startswith(str(p)) else f"{p}: {exc}") from None
    except Exception as exc:
        raise InputError(f"{p}: not a readable DICOM file ({exc})") from None
    try:
        return _read(ds, p)
    except InputError:
        raise
    except Exception as exc:  # an attribute pydicom cannot decode, a sequence of the wrong shape
        raise InputError(f"{p}: not a readable Spatial Registration ({type(exc).__name__}: {exc})") from None


def _read(ds, p: Path) -> SpatialRegistration:
    import pydicom

    sop_class = str(ds.get("SOPClassUID", "") or "")
    if sop_class != SPATIAL_REGISTRATION_STORAGE:
        name = getattr(pydicom.uid.UID(sop_class), "name", sop_class) if sop_class else "(none)"
        raise InputError(f"{p}: SOPClassUID (0008,0016) is {name}, not Spatial Registration Storage "
                         f"({SPATIAL_REGISTRATION_STORAGE})")
    frame_uid = str(ds.get("FrameOfReferenceUID", "") or "")
    if not frame_uid:
        raise InputError(f"{p}: no FrameOfReferenceUID (0020,0052): the registered frame of reference is unknown")
    # An item in the object's own frame of reference registers it to itself (some
    # writers add one, identity, for the fixed images): it says nothing about the scan.
    items = [it for it in ds.get("RegistrationSequence", []) or []
             if str(it.get("FrameOfReferenceUID", "") or "") != frame_uid]
    if len(items) != 1:
        raise InputError(f"{p}: RegistrationSequence (0070,0308) registers {len(items)} frames of reference to "
                         f"{frame_uid}; zframe reads an object with exactly one (the scan's)")
    item = items[0]
    m = _item_matrix(item, p)
    try:
        lps_to_frame = RigidTransform.from_matrix(m, tol=_RIGID_TOL)
    except ValueError as exc:
        raise InputError(f"{p}: FrameOfReferenceTransformationMatrix (3006,00C6) is not rigid: {exc}") from None
    from_ds = lps_to_frame.inverse().with_names("frame", "lps")
    quality, exact_pose = _private(ds, p)
    pose, exact = from_ds, False
    if exact_pose is not None:
        d_t = float(np.abs(exact_pose[:3, 3] - from_ds.translation).max())
        d_r = float(np.abs(exact_pose[:3, :3] - from_ds.rotation).max())
        if max(d_t, d_r) > COPY_AGREEMENT:
            raise InputError(f"{p}: zframe's exact pose (0071,xx09) and FrameOfReferenceTransformationMatrix "
                             f"(3006,00C6) disagree by {max(d_t, d_r):.3g} (more than {COPY_AGREEMENT:g}): one of "
                             "them was changed after writing; the object cannot be trusted")
        pose, exact = RigidTransform.from_matrix(exact_pose, tol=_RIGID_TOL, source="frame", target="lps"), True
    series_uid, instances = None, []
    for ref in ds.get("ReferencedSeriesSequence", []) or []:
        series_uid = series_uid or str(ref.get("SeriesInstanceUID", "") or "") or None
    for ref in item.get("ReferencedImageSequence", []) or []:
        instances.append((str(ref.get("ReferencedSOPClassUID", "")), str(ref.get("ReferencedSOPInstanceUID", ""))))
    scan_uid = str(item.get("FrameOfReferenceUID", "") or "") or None
    return SpatialRegistration(
        path=str(p), frame_to_lps=pose, lps_to_frame_matrix=m, exact=exact, frame_uid=frame_uid,
        scan_frame_uid=scan_uid, series_uid=series_uid, study_uid=str(ds.get("StudyInstanceUID", "") or ""),
        sop_instance_uid=str(ds.get("SOPInstanceUID", "") or ""), patient_id=str(ds.get("PatientID", "") or ""),
        content_datetime=f"{ds.get('ContentDate', '')}{ds.get('ContentTime', '')}", instances=tuple(instances),
        quality=quality)


def _item_matrix(item, p: Path) -> np.ndarray:
    regs = item.get("MatrixRegistrationSequence", []) or []
    if len(regs) != 1:
        raise InputError(f"{p}: MatrixRegistrationSequence (0070,0309) has {len(regs)} items; the standard "
                         "allows exactly one")
    matrices = regs[0].get("MatrixSequence", []) or []
    if len(matrices) != 1:
        raise InputError(f"{p}: MatrixSequence (0070,030A) holds {len(matrices)} matrices; zframe reads a "
                         "registration of one matrix")
    mat = matrices[0]
    kind = str(mat.get("FrameOfReferenceTransformationMatrixType", "") or "")
    if kind != "RIGID":
        raise InputError(f"{p}: FrameOfReferenceTransformationMatrixType (0070,030C) is {kind or '(empty)'}, not "
                         "RIGID: it is not a pose")
    values = mat.get("FrameOfReferenceTransformationMatrix")
    try:
        m = np.array([float(v) for v in values], float)
    except (TypeError, ValueError):
        raise InputError(f"{p}: FrameOfReferenceTransformationMatrix (3006,00C6) is not 16 numbers: "
                         f"{values!r}") from None
    if m.shape != (16,) or not np.isfinite(m).all():
        got = f"{m.size} values" if m.shape != (16,) else f"{int((~np.isfinite(m)).sum())} NaN or infinite values"
        raise InputError(f"{p}: FrameOfReferenceTransformationMatrix (3006,00C6) must hold 16 finite numbers, "
                         f"got {got}")
    return m.reshape(4, 4)


def _private(ds, p: Path):
    """(RegistrationQuality, exact frame_to_lps 4x4) from zframe's block, or (None, None)."""
    try:
        block = ds.private_block(PRIVATE_GROUP, PRIVATE_CREATOR)
    except KeyError:
        return None, None

    def get(keyword):
        offset = _OFFSET[keyword]
        return block[offset].value if offset in block else None

    def real(value):
        return None if value is None else float(value)

    target = get("tre_target_frame_mm")
    exact = get("frame_to_lps")
    if exact is not None:
        exact = np.asarray(list(exact) if not np.isscalar(exact) else [exact], float)
        if exact.shape != (16,) or not np.isfinite(exact).all():
            raise InputError(f"{p}: zframe's exact pose (0071,xx09) must hold 16 finite numbers")
        exact = exact.reshape(4, 4)
    quality = RegistrationQuality(
        verdict=str(get("verdict") or ""),
        residual_rms_mm=real(get("residual_rms_mm")),
        tre_95_mm=real(get("tre_95_mm")),
        tre_target_frame_mm=None if target is None else tuple(float(v) for v in target),
        zframe_version=get("zframe_version"),
        frame_model=get("frame_model"),
        frame_geometry_sha256=get("frame_geometry_sha256"),
        method=get("method"),
    )
    return quality, exact
