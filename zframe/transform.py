"""Rigid transforms with explicit directions and spaces.

A :class:`RigidTransform` maps points from a *source* space into a *target* space,
``p_target = R @ p_source + t`` (millimetres). Name variables after the direction,
``frame_to_lps``, ``robot_to_frame``; composition then reads like a chain::

    image_to_robot = frame_to_robot @ image_to_frame

Spaces used in zframe:

- ``frame``: the Z-frame model's own coordinates (mm), see :mod:`zframe.geometry`.
- ``lps``: DICOM patient coordinates (x to patient Left, y to Posterior, z to Superior).
- ``ras``: the same patient space with x and y negated (3D Slicer, NIfTI world).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["RigidTransform", "LPS_TO_RAS"]

#: Matrix converting LPS coordinates to RAS coordinates (and back: it is its own inverse).
LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])

_ORTHO_TOL = 1e-6


def _validate_rotation(rotation: np.ndarray, tol: float) -> np.ndarray:
    rotation = np.asarray(rotation, dtype=float)
    if rotation.shape != (3, 3):
        raise ValueError(f"rotation must be 3x3, got shape {rotation.shape}")
    if not np.all(np.isfinite(rotation)):
        raise ValueError("rotation contains NaN or infinite values")
    err = np.abs(rotation.T @ rotation - np.eye(3)).max()
    if err > tol:
        raise ValueError(
            f"rotation is not orthonormal: max |R^T R - I| = {err:.3g} > tolerance {tol:.3g}"
        )
    det = np.linalg.det(rotation)
    if det < 0:
        raise ValueError(f"rotation has determinant {det:.6f}: it is a reflection, not a rotation")
    return rotation


@dataclass(frozen=True, eq=False)
class RigidTransform:
    """A proper rigid transform ``p_target = rotation @ p_source + translation`` (mm).

    Parameters
    ----------
    rotation : (3, 3) array_like
        Orthonormal rotation matrix with determinant +1.
    translation : (3,) array_like
        Translation in millimetres, in target-space coordinates.

    Examples
    --------
    >>> import numpy as np
    >>> frame_to_lps = RigidTransform.from_matrix(np.array(
    ...     [[0, -1, 0, 10], [1, 0, 0, 0], [0, 0, 1, -5], [0, 0, 0, 1]], float))
    >>> frame_to_lps.apply([1.0, 0.0, 0.0]).tolist()
    [10.0, 1.0, -5.0]
    >>> (frame_to_lps @ frame_to_lps.inverse()).is_identity()
    True
    """

    rotation: np.ndarray
    translation: np.ndarray

    def __post_init__(self) -> None:
        rotation = _validate_rotation(self.rotation, _ORTHO_TOL * 1e3)
        translation = np.asarray(self.translation, dtype=float).reshape(-1)
        if translation.shape != (3,) or not np.all(np.isfinite(translation)):
            raise ValueError(f"translation must be 3 finite numbers, got {self.translation!r}")
        # Re-orthonormalize within the accepted tolerance so that long chains do not drift.
        u, _, vt = np.linalg.svd(rotation)
        rotation = u @ vt
        rotation.setflags(write=False)
        translation = translation.copy()
        translation.setflags(write=False)
        object.__setattr__(self, "rotation", rotation)
        object.__setattr__(self, "translation", translation)

    # ----------------------------------------------------------------- constructors
    @classmethod
    def identity(cls) -> "RigidTransform":
        """The identity transform."""
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_matrix(cls, matrix: np.ndarray, tol: float = 1e-4) -> "RigidTransform":
        """Build from a 4x4 homogeneous matrix.

        Raises ``ValueError`` naming the defect when the matrix is not a proper rigid
        transform: wrong shape, bottom row not ``[0 0 0 1]``, non-orthonormal rotation
        (beyond ``tol``), or a reflection (determinant -1).
        """
        m = np.asarray(matrix, dtype=float)
        if m.shape != (4, 4):
            raise ValueError(f"matrix must be 4x4, got shape {m.shape}")
        if not np.all(np.isfinite(m)):
            raise ValueError("matrix contains NaN or infinite values")
        if np.abs(m[3] - [0, 0, 0, 1]).max() > tol:
            raise ValueError(f"bottom row must be [0 0 0 1], got {m[3].tolist()}")
        _validate_rotation(m[:3, :3], tol)
        return cls(m[:3, :3], m[:3, 3])

    @classmethod
    def from_quaternion(cls, quat_xyzw, translation=(0.0, 0.0, 0.0)) -> "RigidTransform":
        """Build from a unit quaternion in scalar-last order ``(x, y, z, w)``."""
        q = np.asarray(quat_xyzw, dtype=float)
        if q.shape != (4,) or not np.isfinite(q).all() or np.linalg.norm(q) < 1e-12:
            raise ValueError(f"quaternion must be 4 finite numbers, not all zero: {quat_xyzw!r}")
        return cls(Rotation.from_quat(q).as_matrix(), translation)

    # ----------------------------------------------------------------- conversions
    @property
    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous matrix (a fresh, writable copy)."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation
        return m

    def as_quaternion(self) -> np.ndarray:
        """Rotation as a unit quaternion, scalar-last ``(x, y, z, w)``, with ``w >= 0``."""
        q = Rotation.from_matrix(self.rotation).as_quat()
        return q if q[3] >= 0 else -q

    @property
    def rotation_angle_deg(self) -> float:
        """Angle of the rotation part, degrees, in [0, 180]."""
        c = (np.trace(self.rotation) - 1.0) / 2.0
        return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))

    # ----------------------------------------------------------------- algebra
    def __matmul__(self, other: "RigidTransform") -> "RigidTransform":
        """Composition: ``(a @ b).apply(p) == a.apply(b.apply(p))``."""
        if not isinstance(other, RigidTransform):
            return NotImplemented
        return RigidTransform(
            self.rotation @ other.rotation, self.rotation @ other.translation + self.translation
        )

    def inverse(self) -> "RigidTransform":
        """The inverse transform (target -> source)."""
        rt = self.rotation.T
        return RigidTransform(rt, -rt @ self.translation)

    def apply(self, points) -> np.ndarray:
        """Map points (shape ``(3,)`` or ``(N, 3)``, mm) from source to target space."""
        p = np.asarray(points, dtype=float)
        if p.shape[-1] != 3:
            raise ValueError(f"points must have 3 coordinates in the last axis, got {p.shape}")
        return p @ self.rotation.T + self.translation

    def apply_vector(self, vectors) -> np.ndarray:
        """Rotate direction vectors (no translation)."""
        return np.asarray(vectors, dtype=float) @ self.rotation.T

    def is_identity(self, tol_mm: float = 1e-9, tol_deg: float = 1e-7) -> bool:
        """True when translation and rotation angle are both below the tolerances."""
        return bool(
            np.linalg.norm(self.translation) <= tol_mm and self.rotation_angle_deg <= tol_deg
        )

    # ----------------------------------------------------------------- LPS / RAS
    def target_lps_to_ras(self) -> "RigidTransform":
        """Re-express the *target* space from LPS into RAS (``x_to_lps`` -> ``x_to_ras``)."""
        return RigidTransform.from_matrix(LPS_TO_RAS @ self.matrix)

    def target_ras_to_lps(self) -> "RigidTransform":
        """Re-express the *target* space from RAS into LPS (``x_to_ras`` -> ``x_to_lps``)."""
        return RigidTransform.from_matrix(LPS_TO_RAS @ self.matrix)

    def __repr__(self) -> str:
        rows = np.array2string(self.matrix, precision=5, suppress_small=True, separator=", ")
        return f"RigidTransform(\n{rows})"


def rotation_error_deg(a: RigidTransform, b: RigidTransform) -> float:
    """Angle (deg) of the rotation ``a^-1 b``: how far apart two orientations are."""
    return (a.inverse() @ b).rotation_angle_deg
