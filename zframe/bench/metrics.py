"""Error metrics of a benchmark trial (every pose maps frame -> LPS, mm).

Absolute errors compare an estimated pose ``E`` with the phantom's true pose ``T``:

- translation error (mm): ``|t_E - t_T|``, the error of the frame origin;
- rotation error (deg): the angle of ``R_T^T R_E``;
- target registration error, TRE (mm): ``|E(p) - T(p)|`` at a target ``p`` given in
  frame coordinates (default: 100 mm from the frame centre along frame +z).

Relative motion (the seed paper's Table 1): the same frame is rendered at a base pose
``B`` and after a known move ``M`` given in the frame's own base coordinates (the moved
pose is ``A = B M``). The recovered move is ``M_est = B_est^-1 A_est``; its errors are
the three above for ``M_est`` against ``M`` plus the paper's scalar errors,
displacement ``| |t(M_est)| - |t(M)| |`` (mm) and angle
``| angle(M_est) - angle(M) |`` (deg).

Rotation angles come from :func:`zframe.transform.rotation_angle_deg` (``atan2``, so
tiny angles keep their precision).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..transform import RigidTransform, rotation_angle_deg

__all__ = [
    "pose_errors", "relative_motion", "RelativeErrors", "relative_motion_errors", "default_target",
    "move_transform",
]


def _plain(t: RigidTransform) -> RigidTransform:
    return t.with_names(None, None)


def pose_errors(estimate: RigidTransform, truth: RigidTransform, target_frame) -> tuple[float, float, float]:
    """Errors of an estimated pose against the true pose.

    Parameters
    ----------
    estimate, truth : RigidTransform
        Estimated and true poses, frame -> LPS (mm).
    target_frame : (3,) array_like
        TRE target in frame coordinates, mm.

    Returns
    -------
    translation_error_mm : float
        ``|t_est - t_true|``: error of the frame origin, mm.
    rotation_error_deg : float
        Angle of ``R_true^T R_est``, degrees.
    tre_mm : float
        ``|est(p) - true(p)|`` at the target, mm.
    """
    e, t = _plain(estimate), _plain(truth)
    p = np.asarray(target_frame, float)
    trans = float(np.linalg.norm(e.translation - t.translation))
    rot = rotation_angle_deg(t.rotation.T @ e.rotation)
    tre = float(np.linalg.norm(e.apply(p) - t.apply(p)))
    return trans, rot, tre


def relative_motion(before: RigidTransform, after: RigidTransform) -> RigidTransform:
    """The move ``M`` of a frame in its own base coordinates: ``after = before M``.

    Parameters
    ----------
    before, after : RigidTransform
        Poses (frame -> LPS, mm) at the base position and after the move.

    Returns
    -------
    RigidTransform
        ``before^-1 after``: frame-after -> frame-before coordinates (mm).
    """
    return _plain(before).inverse() @ _plain(after)


@dataclass(frozen=True)
class RelativeErrors:
    """Errors of a recovered relative motion (see the module docstring).

    Attributes
    ----------
    translation_error_mm : float
        ``|t(M_est) - t(M)|``, mm.
    rotation_error_deg : float
        Angle of ``R(M)^T R(M_est)``, degrees.
    tre_mm : float
        ``|M_est(p) - M(p)|`` at the target ``p`` (frame coordinates), mm.
    displacement_error_mm : float
        Paper's scalar error ``| |t(M_est)| - |t(M)| |``, mm.
    angle_error_deg : float
        Paper's scalar error ``| angle(M_est) - angle(M) |``, degrees.
    """

    translation_error_mm: float
    rotation_error_deg: float
    tre_mm: float
    displacement_error_mm: float
    angle_error_deg: float


def relative_motion_errors(
    before_est: RigidTransform, after_est: RigidTransform, true_move: RigidTransform, target_frame
) -> RelativeErrors:
    """Errors of the relative motion recovered from two localizations.

    Parameters
    ----------
    before_est, after_est : RigidTransform
        Estimated poses (frame -> LPS, mm) before and after the move.
    true_move : RigidTransform
        The known move ``M`` in frame base coordinates (``after = before M``).
    target_frame : (3,) array_like
        TRE target, frame coordinates, mm.

    Returns
    -------
    RelativeErrors
    """
    m_est = relative_motion(before_est, after_est)
    m = _plain(true_move)
    trans, rot, tre = pose_errors(m_est, m, target_frame)
    disp = abs(float(np.linalg.norm(m_est.translation)) - float(np.linalg.norm(m.translation)))
    ang = abs(m_est.rotation_angle_deg - m.rotation_angle_deg)
    return RelativeErrors(trans, rot, tre, disp, ang)


def default_target(frame_centre, distance_mm: float = 100.0) -> np.ndarray:
    """The default TRE target: ``distance_mm`` from the frame centre along frame +z.

    Parameters
    ----------
    frame_centre : (3,) array_like
        Frame centre, frame coordinates (mm).
    distance_mm : float
        Distance along frame +z, mm.

    Returns
    -------
    (3,) ndarray
        Target, frame coordinates (mm).

    Examples
    --------
    >>> default_target([1.0, 2.0, 3.0]).tolist()
    [1.0, 2.0, 103.0]
    """
    return np.asarray(frame_centre, float) + np.array([0.0, 0.0, float(distance_mm)])


def move_transform(move) -> RigidTransform:
    """The rigid move of a relative-motion condition.

    Parameters
    ----------
    move : ((3,) mm, float deg)
        Translation in frame base coordinates and a rotation about the frame z axis
        through the frame origin (the rotation is applied first).

    Returns
    -------
    RigidTransform
        ``M`` with ``after = before M``.
    """
    t, angle = move
    a = math.radians(float(angle))
    rot = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return RigidTransform(rot, np.asarray(t, float))
