"""Classic MR instances as one Enhanced MR Image Storage instance (a multi-frame file), for
the node's tests (``test_scanner``, ``test_listen_track``)."""

from __future__ import annotations

from pathlib import Path

import pydicom


def enhanced_mr(files, path: Path, series_uid: str, sop_uid: str, description: str = "zframe enhanced",
                instance_number: int | None = None, frame_times: bool = False) -> Path:
    """Write the classic MR ``files`` (one frame each, in the order given) as one Enhanced MR
    instance at ``path``. ``frame_times``: each frame's FrameAcquisitionDateTime is its
    source's AcquisitionDate + AcquisitionTime, and the instance's AcquisitionDateTime the
    first frame's (else the file has no times)."""
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian
    from pynetdicom.sop_class import EnhancedMRImageStorage

    frames = [pydicom.dcmread(f) for f in files]
    first = frames[0]
    ds = Dataset()
    for kw in ("PatientName", "PatientID", "StudyInstanceUID", "FrameOfReferenceUID", "Modality", "Rows", "Columns",
               "SamplesPerPixel", "PhotometricInterpretation", "BitsAllocated", "BitsStored", "HighBit",
               "PixelRepresentation"):
        setattr(ds, kw, getattr(first, kw))
    ds.SOPClassUID = EnhancedMRImageStorage
    ds.SOPInstanceUID = sop_uid
    ds.SeriesInstanceUID = series_uid
    ds.SeriesDescription = description
    if instance_number is not None:
        ds.InstanceNumber = instance_number
    ds.NumberOfFrames = len(frames)
    orient, measures, rescale = Dataset(), Dataset(), Dataset()
    orient.ImageOrientationPatient = first.ImageOrientationPatient
    measures.PixelSpacing, measures.SliceThickness = first.PixelSpacing, first.SliceThickness
    rescale.RescaleSlope, rescale.RescaleIntercept, rescale.RescaleType = first.RescaleSlope, first.RescaleIntercept, "US"
    shared = Dataset()
    shared.PlaneOrientationSequence, shared.PixelMeasuresSequence = [orient], [measures]
    shared.PixelValueTransformationSequence = [rescale]
    ds.SharedFunctionalGroupsSequence = [shared]
    per = []
    for f in frames:
        pos, group = Dataset(), Dataset()
        pos.ImagePositionPatient = f.ImagePositionPatient
        group.PlanePositionSequence = [pos]
        if frame_times:
            content = Dataset()
            content.FrameAcquisitionDateTime = f"{f.AcquisitionDate}{f.AcquisitionTime}"
            group.FrameContentSequence = [content]
        per.append(group)
    if frame_times:
        ds.AcquisitionDateTime = f"{first.AcquisitionDate}{first.AcquisitionTime}"
    ds.PerFrameFunctionalGroupsSequence = per
    ds.PixelData = b"".join(f.PixelData for f in frames)
    ds.file_meta = FileMetaDataset()
    ds.file_meta.TransferSyntaxUID = ExplicitVRLittleEndian
    pydicom.dcmwrite(path, ds, enforce_file_format=True)
    return path
