"""zframe: localize an MRI-guided robot from MR images of its Z-frame fiducial.

Poses map **frame** coordinates to DICOM patient coordinates (**LPS**), in mm, unless a
name says otherwise (``frame_to_ras``).
"""

from .errors import InputError
from .geometry import FrameModel, Tube, available_frames, load_frame
from .transform import RigidTransform
from .volume import Volume

__version__ = "0.1.0"

__all__ = [
    "FrameModel",
    "InputError",
    "RigidTransform",
    "Tube",
    "Volume",
    "available_frames",
    "load_frame",
]
