"""zframe: localize an MRI-guided robot from MR images of its Z-frame fiducial.

Poses map **frame** coordinates to DICOM patient coordinates (**LPS**), in mm, unless a
name says otherwise (``frame_to_ras``).
"""

from .calibration import CalibrationResult, calibrate
from .errors import InputError, LocalizationError, SolveError, ZframeError
from .geometry import FrameModel, Tube, available_frames, load_frame
from .igtl import IgtlError, parse_host_port, send_transform
from .phantom import Phantom, Scenario, available_scenarios, load_scenario, render_phantom, write_phantom
from .registration import (
    IcpResult,
    PivotCalibrationResult,
    RegistrationResult,
    TrePrediction,
    icp,
    pivot_calibration,
    predict_tre,
    register_points,
)
from .transform import RigidTransform, read_itk_tfm, rotation_error_deg, write_itk_tfm
from .volume import Volume

__version__ = "0.1.0"

__all__ = [
    "CalibrationResult",
    "calibrate",
    "FrameModel",
    "InputError",
    "LocalizationError",
    "SolveError",
    "ZframeError",
    "IcpResult",
    "IgtlError",
    "Phantom",
    "PivotCalibrationResult",
    "RegistrationResult",
    "RigidTransform",
    "Scenario",
    "TrePrediction",
    "Tube",
    "Volume",
    "available_frames",
    "available_scenarios",
    "icp",
    "load_frame",
    "load_scenario",
    "parse_host_port",
    "pivot_calibration",
    "predict_tre",
    "read_itk_tfm",
    "register_points",
    "render_phantom",
    "rotation_error_deg",
    "send_transform",
    "write_itk_tfm",
    "write_phantom",
]
