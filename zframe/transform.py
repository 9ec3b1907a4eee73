"""Rigid transforms with explicit directions and spaces.

A :class:`RigidTransform` maps points from a *source* space into a *target* space,
``p_target = R @ p_source + t`` (millimetres). Name variables after the direction,
``frame_to_lps``, ``robot_to_frame``; composition then reads like a chain::

    image_to_robot = frame_to_robot @ image_to_frame

The inner names of a product must match (``frame`` above). A transform can carry the
names itself (``source=``/``target=`` labels); ``@`` then refuses a chain whose inner
names differ, which catches the classic "inverse forgotten" bug at run time.

Spaces used in zframe:

- ``frame``: the Z-frame model's own coordinates (mm), see :mod:`zframe.geometry`.
- ``lps``: DICOM patient coordinates (x to patient Left, y to Posterior, z to Superior).
- ``ras``: the same patient space with x and y negated (3D Slicer, NIfTI world).

Conventions stated once:

- Quaternions are scalar-last ``(x, y, z, w)`` unless ``scalar_first=True``.
- Rotation vectors are in radians (``from_rotvec``) or degrees (``from_rotvec_deg``):
  axis times angle, right-handed.
- Euler angles are in degrees, about the axes named in ``axes`` in that order, either
  *extrinsic* (about the fixed target axes) or *intrinsic* (about the rotating axes);
  you must say which (``intrinsic=True/False``), there is no default. These are the
  conventions of :class:`scipy.spatial.transform.Rotation` (lower-case sequence =
  extrinsic, upper-case = intrinsic).
- ITK transform files (``.tfm``/``.txt``) are read and written the way 3D Slicer does for
  a linear transform node, see :func:`write_itk_tfm`.
"""

from __future__ import annotations

import math
import numbers
import os
from dataclasses import dataclass

import numpy as np

from .errors import InputError

__all__ = [
    "LPS_TO_RAS",
    "MAX_MATRIX_TOL",
    "RigidTransform",
    "itk_tfm_text",
    "read_itk_tfm",
    "rotation_angle_deg",
    "rotation_error_deg",
    "write_itk_tfm",
]


def _rotation():
    """scipy's ``Rotation`` class, imported when first needed: the pipeline itself never
    calls it (its solvers and checks work on matrices), so ``import zframe.localization``
    and a localization do without scipy.spatial (about 0.1 s and 10 MB; issue 21)."""
    from scipy.spatial.transform import Rotation

    return Rotation


#: Matrix converting LPS coordinates to RAS coordinates (and back: it is its own inverse).
LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])

_ORTHO_TOL = 1e-6

#: Largest ``tol`` :meth:`RigidTransform.from_matrix` accepts: beyond it a matrix far
#: from any rotation would be "repaired" into one (0.1 is about 6 degrees of skew).
MAX_MATRIX_TOL = 0.1


def _real_array(value, name: str) -> np.ndarray:
    """``value`` as a float array; ``TypeError`` naming ``name`` unless every element is
    a real number (not complex, text, bool, None or an object numpy cannot read)."""
    if isinstance(value, RigidTransform):
        raise TypeError(f"{name} must be numbers, got a RigidTransform (use its .matrix)")
    try:
        a = np.asarray(value)
    except (TypeError, ValueError) as exc:  # ragged nested lists
        raise TypeError(f"{name} must be an array of real numbers, got {type(value).__name__} ({exc})") from None
    if a.dtype.kind == "O":
        flat = a.reshape(-1)
        if not all(isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_)) for v in flat):
            bad = next(v for v in flat if not isinstance(v, numbers.Real) or isinstance(v, (bool, np.bool_)))
            raise TypeError(f"{name} must hold real numbers, got {type(bad).__name__} {bad!r}")
        return np.array([float(v) for v in flat], float).reshape(a.shape)
    if a.dtype.kind not in "iuf":
        what = "complex numbers" if a.dtype.kind == "c" else f"dtype {a.dtype}"
        raise TypeError(f"{name} must hold real numbers, got {what}")
    return a.astype(float)


def _tolerance(value, name: str, upper: float | None = None) -> float:
    """A tolerance argument: a finite real number >= 0 (and <= ``upper``)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {value!r}")
    v = float(value)
    if not np.isfinite(v) or v < 0 or (upper is not None and v > upper):
        limit = f" and at most {upper:g}" if upper is not None else ""
        raise ValueError(f"{name} must be a finite number >= 0{limit}, got {value!r}")
    return v


def _flag(value, name: str) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def _check_transform(value, name: str) -> RigidTransform:
    if not isinstance(value, RigidTransform):
        raise TypeError(f"{name} must be a RigidTransform, got {type(value).__name__}")
    return value


def _validate_rotation(rotation: np.ndarray, tol: float) -> np.ndarray:
    rotation = _real_array(rotation, "rotation")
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


def _swap_space_suffix(label: str | None, old: str, new: str, which: str) -> str | None:
    """Relabel ``x_lps`` -> ``x_ras`` (or ``lps`` -> ``ras``) when a side changes convention.

    A label that ends in the *new* convention already means the caller is converting the
    wrong side: refuse rather than produce a transform whose name lies.
    """
    if label is None:
        return None
    if label.endswith(new):
        raise ValueError(
            f"{which} space is labelled {label!r}, already {new.upper()}: "
            f"converting it from {old.upper()} would be wrong"
        )
    if label.endswith(old):
        return label[: -len(old)] + new
    # A label that names no convention ("scanner", "robot") cannot be relabelled safely.
    return None


def _check_euler_axes(axes: str) -> str:
    if (
        not isinstance(axes, str)
        or len(axes) != 3
        or any(a not in "xyz" for a in axes.lower())
        or axes.lower()[0] == axes.lower()[1]
        or axes.lower()[1] == axes.lower()[2]
    ):
        raise ValueError(
            f"axes must be 3 letters from 'xyz' with no axis twice in a row, e.g. 'xyz' or "
            f"'zyx' or 'zxz'; got {axes!r}"
        )
    return axes.lower()


@dataclass(frozen=True, eq=False)
class RigidTransform:
    """A proper rigid transform ``p_target = rotation @ p_source + translation`` (mm).

    Parameters
    ----------
    rotation : (3, 3) array_like
        Orthonormal rotation matrix with determinant +1.
    translation : (3,) array_like
        Translation in millimetres, in target-space coordinates.
    source, target : str, optional
        Names of the spaces (e.g. ``"frame"``, ``"ras"``). When both operands of ``@``
        carry names, the inner names must agree or ``ValueError`` is raised; ``None``
        (the default) means unnamed and is never checked.

    Examples
    --------
    >>> import numpy as np
    >>> frame_to_lps = RigidTransform.from_matrix(np.array(
    ...     [[0, -1, 0, 10], [1, 0, 0, 0], [0, 0, 1, -5], [0, 0, 0, 1]], float))
    >>> frame_to_lps.apply([1.0, 0.0, 0.0]).tolist()
    [10.0, 1.0, -5.0]
    >>> (frame_to_lps @ frame_to_lps.inverse()).is_identity()
    True

    Named spaces catch a chain written in the wrong order:

    >>> frame_to_ras = RigidTransform.from_translation([0, 0, 100], source="frame", target="ras")
    >>> frame_to_robot = RigidTransform.from_translation([5, 0, 0], source="frame", target="robot")
    >>> robot_to_ras = frame_to_ras @ frame_to_robot.inverse()
    >>> robot_to_ras.source, robot_to_ras.target
    ('robot', 'ras')
    >>> frame_to_ras @ frame_to_robot  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: cannot compose frame_to_ras @ frame_to_robot: inner spaces differ ...
    """

    rotation: np.ndarray
    translation: np.ndarray
    source: str | None = None
    target: str | None = None

    # numpy defers to Python's operators, so ``transform @ array`` (and the reverse) is a
    # TypeError instead of a confusing broadcast error.
    __array_ufunc__ = None

    def __post_init__(self) -> None:
        rotation = _validate_rotation(self.rotation, _ORTHO_TOL * 1e3)
        translation = _real_array(self.translation, "translation").reshape(-1)
        if translation.shape != (3,) or not np.all(np.isfinite(translation)):
            raise ValueError(f"translation must be 3 finite numbers, got {self.translation!r}")
        for label in (self.source, self.target):
            if label is not None and (not isinstance(label, str) or not label):
                raise ValueError(f"space names must be non-empty strings or None, got {label!r}")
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
    def _computed(cls, rotation: np.ndarray, translation: np.ndarray) -> RigidTransform:
        """An unnamed transform from a rotation this package computed itself (a solver's
        Kabsch or Rodrigues product: orthonormal to rounding), without the checks and the
        re-orthonormalization that user input gets; for the pose solvers' inner loops."""
        obj = object.__new__(cls)
        r = np.array(rotation, dtype=float)
        t = np.array(translation, dtype=float).reshape(3)
        r.setflags(write=False)
        t.setflags(write=False)
        for name, value in (("rotation", r), ("translation", t), ("source", None), ("target", None)):
            object.__setattr__(obj, name, value)
        return obj

    @classmethod
    def identity(cls, *, source: str | None = None, target: str | None = None) -> RigidTransform:
        """The identity transform."""
        return cls(np.eye(3), np.zeros(3), source, target)

    @classmethod
    def from_translation(
        cls, translation_mm, *, source: str | None = None, target: str | None = None
    ) -> RigidTransform:
        """A pure translation (mm).

        >>> RigidTransform.from_translation([1, 2, 3]).apply([0, 0, 0]).tolist()
        [1.0, 2.0, 3.0]
        """
        return cls(np.eye(3), translation_mm, source, target)

    @classmethod
    def from_matrix(
        cls,
        matrix: np.ndarray,
        tol: float = 1e-4,
        *,
        source: str | None = None,
        target: str | None = None,
    ) -> RigidTransform:
        """Build from a 4x4 homogeneous matrix.

        Raises ``ValueError`` naming the defect when the matrix is not a proper rigid
        transform: wrong shape, bottom row not ``[0 0 0 1]``, non-orthonormal rotation
        (beyond ``tol``), or a reflection (determinant -1); ``TypeError`` when it does
        not hold real numbers (complex, text, None). ``tol`` (dimensionless, max
        ``|R^T R - I|`` and bottom-row deviation) must be in [0, ``MAX_MATRIX_TOL``]; a
        rotation accepted within it is re-orthonormalized.

        >>> RigidTransform.from_matrix(np.diag([1.0, 1.0, -1.0, 1.0]))
        Traceback (most recent call last):
        ...
        ValueError: rotation has determinant -1.000000: it is a reflection, not a rotation
        """
        tol = _tolerance(tol, "tol", MAX_MATRIX_TOL)
        m = _real_array(matrix, "matrix")
        if m.shape != (4, 4):
            raise ValueError(f"matrix must be 4x4, got shape {m.shape}")
        if not np.all(np.isfinite(m)):
            raise ValueError("matrix contains NaN or infinite values")
        if np.abs(m[3] - [0, 0, 0, 1]).max() > tol:
            raise ValueError(f"bottom row must be [0 0 0 1], got {m[3].tolist()}")
        rotation = _validate_rotation(m[:3, :3], tol)
        u, _, vt = np.linalg.svd(rotation)  # the nearest rotation (det +1 was checked)
        return cls(u @ vt, m[:3, 3], source, target)

    @classmethod
    def from_quaternion(
        cls,
        quat_xyzw,
        translation=(0.0, 0.0, 0.0),
        *,
        scalar_first: bool = False,
        source: str | None = None,
        target: str | None = None,
    ) -> RigidTransform:
        """Build from a quaternion, scalar-last ``(x, y, z, w)`` by default.

        With ``scalar_first=True`` the quaternion is read as ``(w, x, y, z)`` (the order
        of e.g. ITK's versor print-out and many robot controllers). The quaternion is
        normalised; ``q`` and ``-q`` give the same rotation.

        >>> half = np.sqrt(0.5)   # 90 degrees about z
        >>> RigidTransform.from_quaternion([0, 0, half, half]).apply([1, 0, 0]).round(12).tolist()
        [0.0, 1.0, 0.0]
        >>> wxyz = RigidTransform.from_quaternion([half, 0, 0, half], scalar_first=True)
        >>> round(wxyz.rotation_angle_deg, 9)
        90.0
        """
        q = _real_array(quat_xyzw, "quaternion")
        if q.shape != (4,) or not np.isfinite(q).all() or np.linalg.norm(q) < 1e-12:
            raise ValueError(f"quaternion must be 4 finite numbers, not all zero: {quat_xyzw!r}")
        if _flag(scalar_first, "scalar_first"):
            q = np.roll(q, -1)  # (w, x, y, z) -> (x, y, z, w), scipy's order
        return cls(_rotation().from_quat(q).as_matrix(), translation, source, target)

    @classmethod
    def from_rotvec(
        cls,
        rotvec_rad,
        translation=(0.0, 0.0, 0.0),
        *,
        source: str | None = None,
        target: str | None = None,
    ) -> RigidTransform:
        """Build from a rotation vector in **radians** (unit axis times angle).

        >>> round(RigidTransform.from_rotvec([0, 0, np.pi / 2]).rotation_angle_deg, 9)
        90.0
        """
        v = _real_array(rotvec_rad, "rotation vector")
        if v.shape != (3,) or not np.isfinite(v).all():
            raise ValueError(f"rotation vector must be 3 finite numbers, got {rotvec_rad!r}")
        return cls(_rotation().from_rotvec(v).as_matrix(), translation, source, target)

    @classmethod
    def from_rotvec_deg(
        cls,
        rotvec_deg,
        translation=(0.0, 0.0, 0.0),
        *,
        source: str | None = None,
        target: str | None = None,
    ) -> RigidTransform:
        """Build from a rotation vector in **degrees** (unit axis times angle in degrees).

        >>> round(RigidTransform.from_rotvec_deg([0, 30, 0]).rotation_angle_deg, 9)
        30.0
        """
        v = _real_array(rotvec_deg, "rotation vector")
        if v.shape != (3,) or not np.isfinite(v).all():
            raise ValueError(f"rotation vector must be 3 finite numbers, got {rotvec_deg!r}")
        return cls.from_rotvec(np.radians(v), translation, source=source, target=target)

    @classmethod
    def from_euler_deg(
        cls,
        axes: str,
        angles_deg,
        translation=(0.0, 0.0, 0.0),
        *,
        intrinsic: bool,
        source: str | None = None,
        target: str | None = None,
    ) -> RigidTransform:
        """Build from Euler angles in **degrees**.

        Parameters
        ----------
        axes : str
            Three axis letters, e.g. ``"xyz"``, ``"zyx"``, ``"zxz"``; the first angle is
            about the first axis.
        angles_deg : (3,) array_like
            Angles in degrees, right-handed.
        intrinsic : bool
            ``False``: extrinsic, rotations about the fixed target axes, applied in the
            order given, so ``R = R_axes[2] @ R_axes[1] @ R_axes[0]``. ``True``: intrinsic,
            each rotation about the already-rotated axes, ``R = R_axes[0] @ R_axes[1] @
            R_axes[2]``. Required: no default, because guessing it is a classic error.

        Examples
        --------
        Extrinsic ``xyz`` with angles ``(a, b, c)`` equals intrinsic ``zyx`` with
        ``(c, b, a)``:

        >>> a = RigidTransform.from_euler_deg("xyz", [10, 20, 30], intrinsic=False)
        >>> b = RigidTransform.from_euler_deg("zyx", [30, 20, 10], intrinsic=True)
        >>> a.is_close(b)
        True
        """
        seq = _check_euler_axes(axes)
        ang = _real_array(angles_deg, "angles_deg")
        if ang.shape != (3,) or not np.isfinite(ang).all():
            raise ValueError(f"angles_deg must be 3 finite numbers, got {angles_deg!r}")
        # scipy: upper-case sequence = intrinsic, lower-case = extrinsic.
        seq = seq.upper() if _flag(intrinsic, "intrinsic") else seq
        return cls(_rotation().from_euler(seq, ang, degrees=True).as_matrix(), translation,
                   source, target)

    # ----------------------------------------------------------------- conversions
    @property
    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous matrix (a fresh, writable copy)."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation
        return m

    def as_quaternion(self, *, scalar_first: bool = False) -> np.ndarray:
        """Rotation as a unit quaternion with non-negative scalar part.

        Scalar-last ``(x, y, z, w)`` by default, ``(w, x, y, z)`` with
        ``scalar_first=True``.

        >>> quarter_turn = RigidTransform.from_rotvec_deg([0, 0, 90])
        >>> quarter_turn.as_quaternion(scalar_first=True).round(6).tolist()
        [0.707107, 0.0, 0.0, 0.707107]
        """
        q = _rotation().from_matrix(self.rotation).as_quat()
        q = q if q[3] >= 0 else -q
        return np.roll(q, 1) if _flag(scalar_first, "scalar_first") else q

    def as_rotvec(self) -> np.ndarray:
        """Rotation vector in **radians** (axis times angle, angle in [0, pi])."""
        return _rotation().from_matrix(self.rotation).as_rotvec()

    def as_rotvec_deg(self) -> np.ndarray:
        """Rotation vector in **degrees** (axis times angle, angle in [0, 180]).

        >>> RigidTransform.from_rotvec_deg([0, 0, 45]).as_rotvec_deg().round(9).tolist()
        [0.0, 0.0, 45.0]
        """
        return np.degrees(self.as_rotvec())

    def as_euler_deg(self, axes: str, *, intrinsic: bool) -> np.ndarray:
        """Euler angles in **degrees**, same convention as :meth:`from_euler_deg`.

        Near gimbal lock the split between the first and third angle is arbitrary (scipy
        then warns); the rotation itself is still reproduced exactly.

        >>> t = RigidTransform.from_euler_deg("zyx", [30, -20, 10], intrinsic=True)
        >>> t.as_euler_deg("zyx", intrinsic=True).round(9).tolist()
        [30.0, -20.0, 10.0]
        """
        seq = _check_euler_axes(axes)
        seq = seq.upper() if _flag(intrinsic, "intrinsic") else seq
        return _rotation().from_matrix(self.rotation).as_euler(seq, degrees=True)

    @property
    def rotation_angle_deg(self) -> float:
        """Angle of the rotation part, degrees, in [0, 180] (see :func:`rotation_angle_deg`)."""
        return rotation_angle_deg(self.rotation)

    @property
    def name(self) -> str:
        """``"source_to_target"`` from the labels (``"?"`` for an unnamed side)."""
        return f"{self.source or '?'}_to_{self.target or '?'}"

    def with_names(self, source: str | None, target: str | None) -> RigidTransform:
        """The same transform with new space names (``None`` = unnamed)."""
        return RigidTransform(self.rotation, self.translation, source, target)

    # ----------------------------------------------------------------- algebra
    def __matmul__(self, other: RigidTransform) -> RigidTransform:
        """Composition: ``(a @ b).apply(p) == a.apply(b.apply(p))``.

        Raises ``ValueError`` when both inner names are set and differ
        (``b.target != a.source``).
        """
        if not isinstance(other, RigidTransform):
            raise TypeError(f"cannot compose a RigidTransform with {type(other).__name__}: wrap a matrix with "
                            "RigidTransform.from_matrix, or map points with .apply")
        if self.source is not None and other.target is not None and self.source != other.target:
            raise ValueError(
                f"cannot compose {self.name} @ {other.name}: inner spaces differ "
                f"({self.source!r} != {other.target!r})"
            )
        return RigidTransform(
            self.rotation @ other.rotation,
            self.rotation @ other.translation + self.translation,
            other.source,
            self.target,
        )

    def inverse(self) -> RigidTransform:
        """The inverse transform (target -> source); the names swap."""
        rt = self.rotation.T
        return RigidTransform(rt, -rt @ self.translation, self.target, self.source)

    def apply(self, points) -> np.ndarray:
        """Map points (shape ``(3,)`` or ``(N, 3)``, mm) from source to target space."""
        p = _real_array(points, "points")
        if p.ndim == 0 or p.shape[-1] != 3:
            raise ValueError(f"points must have 3 coordinates in the last axis, got shape {p.shape}")
        return p @ self.rotation.T + self.translation

    def apply_vector(self, vectors) -> np.ndarray:
        """Rotate direction vectors (shape ``(3,)`` or ``(N, 3)``; no translation)."""
        v = _real_array(vectors, "vectors")
        if v.ndim == 0 or v.shape[-1] != 3:
            raise ValueError(f"vectors must have 3 coordinates in the last axis, got shape {v.shape}")
        return v @ self.rotation.T

    def is_identity(self, tol_mm: float = 1e-9, tol_deg: float = 1e-7) -> bool:
        """True when translation and rotation angle are both below the tolerances."""
        tol_mm, tol_deg = _tolerance(tol_mm, "tol_mm"), _tolerance(tol_deg, "tol_deg")
        return bool(
            np.linalg.norm(self.translation) <= tol_mm and self.rotation_angle_deg <= tol_deg
        )

    def is_close(self, other: RigidTransform, tol_mm: float = 1e-6,
                 tol_deg: float = 1e-6) -> bool:
        """True when ``self`` and ``other`` differ by less than ``tol_mm`` in translation
        and ``tol_deg`` in rotation (names are ignored)."""
        _check_transform(other, "other")
        tol_mm, tol_deg = _tolerance(tol_mm, "tol_mm"), _tolerance(tol_deg, "tol_deg")
        d = self.with_names(None, None).inverse() @ other.with_names(None, None)
        return bool(
            np.linalg.norm(self.translation - other.translation) <= tol_mm
            and d.rotation_angle_deg <= tol_deg
        )

    # ----------------------------------------------------------------- LPS / RAS
    # A transform's *target* side changes convention by left-multiplying with
    # diag(-1, -1, 1); its *source* side by right-multiplying (the matrix is its own
    # inverse). Names ending in "lps"/"ras" follow; other names become unknown (None).
    def target_lps_to_ras(self) -> RigidTransform:
        """Re-express the *target* space from LPS into RAS (``x_to_lps`` -> ``x_to_ras``).

        >>> frame_to_lps = RigidTransform.from_translation([10, 20, 30], source="frame",
        ...                                               target="lps")
        >>> frame_to_ras = frame_to_lps.target_lps_to_ras()
        >>> frame_to_ras.name, frame_to_ras.translation.tolist()
        ('frame_to_ras', [-10.0, -20.0, 30.0])
        """
        return RigidTransform.from_matrix(
            LPS_TO_RAS @ self.matrix, source=self.source,
            target=_swap_space_suffix(self.target, "lps", "ras", "target"))

    def target_ras_to_lps(self) -> RigidTransform:
        """Re-express the *target* space from RAS into LPS (``x_to_ras`` -> ``x_to_lps``)."""
        return RigidTransform.from_matrix(
            LPS_TO_RAS @ self.matrix, source=self.source,
            target=_swap_space_suffix(self.target, "ras", "lps", "target"))

    def source_lps_to_ras(self) -> RigidTransform:
        """Re-express the *source* space from LPS into RAS (``lps_to_x`` -> ``ras_to_x``).

        The result takes RAS points: ``lps_to_x.apply(p_lps) ==
        lps_to_x.source_lps_to_ras().apply(p_ras)`` for the same physical point.
        """
        return RigidTransform.from_matrix(
            self.matrix @ LPS_TO_RAS, target=self.target,
            source=_swap_space_suffix(self.source, "lps", "ras", "source"))

    def source_ras_to_lps(self) -> RigidTransform:
        """Re-express the *source* space from RAS into LPS (``ras_to_x`` -> ``lps_to_x``)."""
        return RigidTransform.from_matrix(
            self.matrix @ LPS_TO_RAS, target=self.target,
            source=_swap_space_suffix(self.source, "ras", "lps", "source"))

    def both_lps_to_ras(self) -> RigidTransform:
        """Re-express *both* sides from LPS into RAS: ``D @ M @ D``, ``D = diag(-1,-1,1,1)``.

        This is what ITK <-> Slicer conversion does (Slicer treats every space as RAS,
        ITK every space as LPS), e.g. a motion ``lps_to_lps`` becomes ``ras_to_ras``.
        """
        return RigidTransform.from_matrix(
            LPS_TO_RAS @ self.matrix @ LPS_TO_RAS,
            source=_swap_space_suffix(self.source, "lps", "ras", "source"),
            target=_swap_space_suffix(self.target, "lps", "ras", "target"))

    def both_ras_to_lps(self) -> RigidTransform:
        """Re-express *both* sides from RAS into LPS (same matrix operation as
        :meth:`both_lps_to_ras`, named for the direction you mean)."""
        return RigidTransform.from_matrix(
            LPS_TO_RAS @ self.matrix @ LPS_TO_RAS,
            source=_swap_space_suffix(self.source, "ras", "lps", "source"),
            target=_swap_space_suffix(self.target, "ras", "lps", "target"))

    def __repr__(self) -> str:
        rows = np.array2string(self.matrix, precision=5, suppress_small=True, separator=", ")
        if self.source is None and self.target is None:
            return f"RigidTransform(\n{rows})"
        return f"RigidTransform({self.name},\n{rows})"


def rotation_angle_deg(rotation) -> float:
    """Angle of a 3x3 rotation matrix, degrees, in [0, 180].

    ``atan2(sin, cos)`` instead of ``arccos(cos)``: arccos loses half the digits near
    0 degrees (``arccos(1 - 1e-16)`` is already ~1e-6 deg), which matters for
    ``is_identity`` and for the tiny errors of a good localization.

    Parameters
    ----------
    rotation : (3, 3) array_like
        Rotation matrix (not re-orthonormalized).

    Returns
    -------
    float
        Rotation angle, degrees.

    Examples
    --------
    >>> c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    >>> round(rotation_angle_deg([[c, -s, 0], [s, c, 0], [0, 0, 1]]), 9)
    30.0
    """
    r = np.asarray(rotation, dtype=float)
    c = (np.trace(r) - 1.0) / 2.0
    s = 0.5 * np.linalg.norm([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return float(np.degrees(math.atan2(s, c)))


def rotation_error_deg(a: RigidTransform, b: RigidTransform) -> float:
    """Angle (deg) of the rotation ``a^-1 b``: how far apart two orientations are.

    Raises ``TypeError`` unless both are :class:`RigidTransform`.
    """
    _check_transform(a, "a")
    _check_transform(b, "b")
    return (a.with_names(None, None).inverse() @ b.with_names(None, None)).rotation_angle_deg


# --------------------------------------------------------------------- ITK files
_ITK_HEADER = "#Insight Transform File V1.0"
_MAX_TFM_BYTES = 2**20  # a linear transform file holds a few hundred bytes
_ITK_LINEAR_TYPES = (
    "AffineTransform_double_3_3",
    "AffineTransform_float_3_3",
    "MatrixOffsetTransformBase_double_3_3",
    "MatrixOffsetTransformBase_float_3_3",
)


def itk_tfm_text(to_parent_ras: RigidTransform) -> str:
    """The text of the ITK transform file 3D Slicer writes for a linear transform node
    whose matrix (``MatrixTransformToParent``, RAS) is ``to_parent_ras``.

    See :func:`write_itk_tfm` for what the numbers in the file mean.
    """
    if not isinstance(to_parent_ras, RigidTransform):
        raise TypeError(f"expected a RigidTransform, got {type(to_parent_ras).__name__}")
    # ITK stores the resampling direction ("from parent") and works in LPS; Slicer
    # converts a RAS matrix to LPS by flipping x and y on both sides (D M D).
    from_parent_lps = to_parent_ras.inverse().with_names(None, None).both_ras_to_lps()
    m = from_parent_lps.matrix
    params = [*m[:3, :3].reshape(-1), *m[:3, 3]]
    fmt = " ".join(repr(float(v)) for v in params)
    return (
        f"{_ITK_HEADER}\n#Transform 0\nTransform: AffineTransform_double_3_3\n"
        f"Parameters: {fmt}\nFixedParameters: 0 0 0\n"
    )


def write_itk_tfm(path: str | os.PathLike, to_parent_ras: RigidTransform) -> None:
    """Write an ITK transform file (``.tfm``/``.txt``) exactly as 3D Slicer would save a
    linear transform node whose to-parent matrix in RAS is ``to_parent_ras`` (for zframe:
    ``frame_to_ras``; dragging the file into Slicer shows that matrix in the Transforms
    module).

    What is in the file: an ``AffineTransform_double_3_3`` holding the **inverse**
    ("from parent", the direction ITK uses for resampling) expressed with **both** sides
    in LPS, ``D @ inv(to_parent_ras) @ D`` with ``D = diag(-1, -1, 1, 1)``. So for
    ``frame_to_ras`` the file maps a parent (patient) point in LPS to the frame point with
    its x and y negated: ``itk.TransformPoint(p_lps) == D3 @ lps_to_frame(p_lps)``. Use
    :func:`read_itk_tfm` to get ``to_parent_ras`` back.

    Parameters
    ----------
    path : str or path-like
        Output file; the ``.tfm`` or ``.txt`` suffix is conventional (not enforced).
    to_parent_ras : RigidTransform
        Child-to-parent transform in RAS, mm (e.g. ``frame_to_ras``).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> frame_to_ras = RigidTransform.from_rotvec_deg([0, 0, 30], [10, -20, 5])
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "ZFrameToScanner.tfm"
    >>> write_itk_tfm(path, frame_to_ras)
    >>> read_itk_tfm(path).is_close(frame_to_ras)
    True
    """
    text = itk_tfm_text(to_parent_ras)
    if not isinstance(path, (str, bytes, os.PathLike)):
        raise TypeError(f"path must be a file path, got {type(path).__name__}")
    with open(path, "w", encoding="ascii", newline="\n") as fh:
        fh.write(text)


def read_itk_tfm(path: str | os.PathLike, tol: float = 1e-4) -> RigidTransform:
    """Read an ITK linear transform file the way 3D Slicer does and return the node's
    to-parent transform in RAS (the inverse of :func:`write_itk_tfm`'s encoding).

    Accepts a single ``AffineTransform_{double,float}_3_3`` or
    ``MatrixOffsetTransformBase_{double,float}_3_3`` (ITK text format, with the centre of
    rotation in ``FixedParameters`` honoured). Raises :class:`~zframe.errors.InputError`
    naming the file for anything else (composite/non-linear transforms, a non-rigid
    matrix, unreadable numbers).
    """
    if not isinstance(path, (str, bytes, os.PathLike)):
        raise TypeError(f"path must be a file path, got {type(path).__name__}")
    tol = _tolerance(tol, "tol", MAX_MATRIX_TOL)
    try:
        if os.path.getsize(path) > _MAX_TFM_BYTES:
            raise InputError(f"{path}: {os.path.getsize(path):,} bytes is not an ITK transform file "
                             f"(at most {_MAX_TFM_BYTES:,})")
    except OSError as exc:
        raise InputError(f"{path}: cannot read ITK transform file: {exc}") from exc
    try:
        with open(path, encoding="utf-8") as fh:
            lines = [ln.strip() for ln in fh]
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read ITK transform file: {exc}") from exc
    if not lines or not lines[0].startswith("#Insight Transform File"):
        raise InputError(f"{path}: not an ITK text transform file (missing "
                         f"'{_ITK_HEADER}' header)")
    fields: dict[str, list[str]] = {}
    for ln in lines:
        if ln.startswith("#") or ":" not in ln:
            continue
        key, value = ln.split(":", 1)
        fields.setdefault(key.strip(), []).append(value.strip())
    types = fields.get("Transform", [])
    if len(types) != 1:
        raise InputError(f"{path}: expected exactly one transform, found {len(types)} "
                         f"({', '.join(types) or 'none'})")
    if types[0] not in _ITK_LINEAR_TYPES:
        raise InputError(f"{path}: transform type {types[0]!r} is not supported; expected "
                         f"one of {', '.join(_ITK_LINEAR_TYPES)}")
    try:
        params = np.array(fields["Parameters"][0].split(), dtype=float)
        fixed = np.array(fields.get("FixedParameters", ["0 0 0"])[0].split() or [0, 0, 0],
                         dtype=float)
    except (KeyError, ValueError) as exc:
        raise InputError(f"{path}: unreadable Parameters/FixedParameters: {exc}") from exc
    if params.shape != (12,) or fixed.shape != (3,):
        raise InputError(f"{path}: expected 12 Parameters and 3 FixedParameters, got "
                         f"{params.size} and {fixed.size}")
    lin = params[:9].reshape(3, 3)
    center = fixed
    # ITK: T(x) = A (x - c) + c + t, i.e. offset = t + c - A c.
    offset = params[9:] + center - lin @ center
    m = np.eye(4)
    m[:3, :3] = lin
    m[:3, 3] = offset
    try:
        from_parent_lps = RigidTransform.from_matrix(m, tol=tol)
    except ValueError as exc:
        raise InputError(f"{path}: the transform is not rigid: {exc}") from exc
    return from_parent_lps.both_lps_to_ras().inverse()
