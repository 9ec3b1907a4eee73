"""Point-based registration for robot code: paired-point fit, TRE prediction, pivot
calibration and ICP.

All coordinates are millimetres. Every function states which space its inputs live in
and which direction the returned :class:`~zframe.transform.RigidTransform` maps:
``register_points(source, target).transform`` is ``source_to_target``, i.e.
``target ≈ transform.apply(source)``.

References
----------
- K. S. Arun, T. S. Huang, S. D. Blostein, "Least-squares fitting of two 3-D point sets",
  IEEE PAMI 9(5), 1987; S. Umeyama, "Least-squares estimation of transformation
  parameters between two point patterns", IEEE PAMI 13(4), 1991 (reflection fix, scale).
- J. M. Fitzpatrick, J. B. West, C. R. Maurer, "Predicting error in rigid-body
  point-based registration", IEEE TMI 17(5), 1998.
- P. J. Besl, N. D. McKay, "A method for registration of 3-D shapes", IEEE PAMI 14(2),
  1992 (ICP).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .transform import RigidTransform

__all__ = [
    "IcpResult",
    "PivotCalibrationResult",
    "RegistrationResult",
    "TrePrediction",
    "icp",
    "pivot_calibration",
    "predict_tre",
    "register_points",
]

# Second singular value of the centred point cloud relative to the first below which the
# points are treated as collinear (rotation about their line is then undetermined).
_COLLINEAR_RTOL = 1e-8
# Smallest/largest singular value of the pivot system below which the poses do not
# determine tip and pivot (rotations all about one axis, or all nearly equal).
_PIVOT_RCOND = 1e-3


def _as_points(points, what: str) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{what} must be an (N, 3) array of points in mm, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError(f"{what} contains NaN or infinite coordinates")
    return p


def _check_spread(centred: np.ndarray, what: str) -> None:
    """Raise if centred (already weight-scaled) points are coincident or collinear."""
    s = np.linalg.svd(centred, compute_uv=False)
    if s[0] <= 1e-12 or s[1] <= _COLLINEAR_RTOL * s[0]:
        kind = "coincident" if s[0] <= 1e-12 else "collinear"
        raise ValueError(
            f"registration is underdetermined: the {what} points are {kind} "
            f"(need at least 3 non-collinear points)"
        )


# --------------------------------------------------------------------- paired points
@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """Result of :func:`register_points`.

    Attributes
    ----------
    transform : RigidTransform
        Source-to-target rigid transform (mm). With ``scale != 1`` it is the rigid part of
        a similarity, applied *after* scaling: ``target ≈ transform.apply(scale *
        source)``; :meth:`apply` does the whole mapping in both cases.
    scale : float
        Isotropic scale factor (1.0 unless ``register_points(..., scale=True)``).
    fre_mm : float
        Fiducial registration error: RMS over all points (unweighted) of the distance
        between each target point and its mapped source point, mm.
    residuals_mm : ndarray, shape (N,)
        Those distances per point, mm, in input order.
    reflection_corrected : bool
        True when the unconstrained least-squares orthogonal fit was a reflection and the
        proper rotation closest to it was returned instead. With good data this only
        happens for (near-)coplanar points; with a large ``fre_mm`` it usually means
        mirrored data (an LPS/RAS mix-up or swapped point order).
    """

    transform: RigidTransform
    scale: float
    fre_mm: float
    residuals_mm: np.ndarray
    reflection_corrected: bool

    @property
    def n_points(self) -> int:
        """Number of point pairs."""
        return int(self.residuals_mm.shape[0])

    @property
    def matrix(self) -> np.ndarray:
        """4x4 matrix of the full mapping (``scale * R`` in the upper-left block)."""
        m = self.transform.matrix
        m[:3, :3] *= self.scale
        return m

    def apply(self, points) -> np.ndarray:
        """Map source points (mm) to target space, including the scale."""
        return self.transform.apply(self.scale * np.asarray(points, dtype=float))


def register_points(
    source,
    target,
    weights=None,
    scale: bool = False,
    *,
    source_space: str | None = None,
    target_space: str | None = None,
) -> RegistrationResult:
    """Least-squares rigid (or similarity) fit of paired points, closed form.

    Finds ``R`` (proper rotation, det +1), ``t`` (and ``s`` with ``scale=True``) minimising
    ``sum_i w_i |target_i - (s R source_i + t)|^2`` by the SVD method of Arun et al. with
    Umeyama's determinant correction, so coplanar points still give a proper rotation and
    mirrored data never returns a reflection.

    Parameters
    ----------
    source, target : (N, 3) array_like
        Corresponding points (row ``i`` of each is the same fiducial), mm, in the source
        and target spaces. N >= 3, not all collinear.
    weights : (N,) array_like, optional
        Non-negative weights (e.g. ``1 / FLE_i^2``); at least 3 non-collinear points must
        have positive weight.
    scale : bool
        Also estimate an isotropic scale (similarity transform). Use it to check
        calibration (e.g. an image pixel-spacing error), not for rigid robot registration.
    source_space, target_space : str, optional
        Names attached to the returned transform (see :class:`RigidTransform`).

    Returns
    -------
    RegistrationResult
        ``.transform`` maps source onto target; ``.fre_mm`` is the RMS residual.

    Raises
    ------
    ValueError
        Shapes differ, fewer than 3 points, NaN, bad weights, or collinear/coincident
        points ("underdetermined").

    Examples
    --------
    >>> import numpy as np
    >>> fiducials_robot = np.array([[0, 0, 0], [50, 0, 0], [0, 40, 0], [0, 0, 30.0]])
    >>> robot_to_ras = RigidTransform.from_rotvec_deg([0, 0, 90], [10, 20, 30])
    >>> fiducials_ras = robot_to_ras.apply(fiducials_robot)
    >>> fit = register_points(fiducials_robot, fiducials_ras, source_space="robot",
    ...                       target_space="ras")
    >>> fit.transform.is_close(robot_to_ras), fit.transform.name, round(fit.fre_mm, 9)
    (True, 'robot_to_ras', 0.0)
    """
    a = _as_points(source, "source")
    b = _as_points(target, "target")
    if a.shape != b.shape:
        raise ValueError(f"source and target must have the same shape, got {a.shape} and {b.shape}")
    n = a.shape[0]
    if n < 3:
        raise ValueError(f"registration is underdetermined: {n} point pair(s), need at least 3")
    if weights is None:
        w = np.full(n, 1.0 / n)
    else:
        w = np.asarray(weights, dtype=float).reshape(-1)
        if w.shape != (n,) or not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
            raise ValueError(
                f"weights must be {n} finite non-negative numbers with a positive sum"
            )
        if np.count_nonzero(w) < 3:
            raise ValueError("registration is underdetermined: fewer than 3 points have "
                             "positive weight")
        w = w / w.sum()

    mu_a = w @ a
    mu_b = w @ b
    ac = a - mu_a
    bc = b - mu_b
    sw = np.sqrt(w)[:, None]
    _check_spread(sw * ac, "source")
    _check_spread(sw * bc, "target")

    # Cross-covariance H = sum_i w_i a_i b_i^T = U S V^T; the best rotation is V D U^T
    # with D = diag(1, 1, det(V U^T)) (Umeyama): flipping the weakest axis when the
    # plain Arun solution V U^T would be a reflection.
    h = (w[:, None] * ac).T @ bc
    u, s, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    d = 1.0 if d == 0 else d
    dmat = np.diag([1.0, 1.0, d])
    rot = vt.T @ dmat @ u.T
    if scale:
        var_a = float(np.sum(w * np.sum(ac * ac, axis=1)))
        sc = float(np.sum(s * np.diag(dmat)) / var_a)
    else:
        sc = 1.0
    trans = mu_b - sc * rot @ mu_a
    transform = RigidTransform(rot, trans, source_space, target_space)
    residuals = np.linalg.norm(b - (sc * a @ transform.rotation.T + transform.translation), axis=1)
    return RegistrationResult(
        transform=transform,
        scale=sc,
        fre_mm=float(np.sqrt(np.mean(residuals**2))),
        residuals_mm=residuals,
        reflection_corrected=bool(d < 0),
    )


# --------------------------------------------------------------------- TRE prediction
@dataclass(frozen=True, eq=False)
class TrePrediction:
    """Expected registration errors from :func:`predict_tre` (all RMS, mm).

    Attributes
    ----------
    tre_rms_mm : ndarray, shape (M,)
        Expected RMS target registration error at each target.
    fre_rms_mm : float
        Expected RMS fiducial registration error, ``sqrt(1 - 2/N) * FLE``.
    fle_rms_mm : float
        The fiducial localisation error the prediction assumed.
    principal_axes : ndarray, shape (3, 3)
        Rows: unit principal axes of the fiducial configuration (in the fiducials' space).
    axis_rms_distance_mm : ndarray, shape (3,)
        ``f_k``: RMS distance of the fiducials from each principal axis (through their
        centroid).
    n_fiducials : int
        N.
    """

    tre_rms_mm: np.ndarray
    fre_rms_mm: float
    fle_rms_mm: float
    principal_axes: np.ndarray
    axis_rms_distance_mm: np.ndarray
    n_fiducials: int



def predict_tre(fiducials, targets, fle_rms_mm: float) -> TrePrediction:
    """Expected RMS target registration error of a rigid paired-point registration.

    Fitzpatrick, West & Maurer (1998), for N fiducials with independent, isotropic,
    identically distributed localisation error of RMS magnitude ``FLE`` (3D, mm):

    ``TRE^2(r) ≈ FLE^2 / N * (1 + (1/3) * sum_k d_k^2 / f_k^2)``

    where ``d_k`` is the distance of target ``r`` from principal axis ``k`` of the
    fiducial configuration and ``f_k`` the RMS distance of the fiducials from that axis;
    also ``FRE^2 ≈ (1 - 2/N) FLE^2``. First-order in FLE: valid when FLE is small
    compared with the fiducial spread. ``FLE`` is the total error of a pair (if both
    spaces have localisation error, add the variances).

    Parameters
    ----------
    fiducials : (N, 3) array_like
        Fiducial positions, mm (either space: the formula is invariant to the rigid map).
    targets : (3,) or (M, 3) array_like
        Target positions in the same space, mm.
    fle_rms_mm : float
        RMS fiducial localisation error, mm.

    Examples
    --------
    Four fiducials at the corners of a tetrahedron; TRE is smallest at their centroid,
    where it is ``FLE / sqrt(N)``:

    >>> fid = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]) * 50.0
    >>> pred = predict_tre(fid, [[0, 0, 0], [0, 0, 100]], fle_rms_mm=1.0)
    >>> pred.tre_rms_mm.round(4).tolist(), round(pred.fre_rms_mm, 4)
    ([0.5, 0.7638], 0.7071)
    """
    x = _as_points(fiducials, "fiducials")
    r = np.asarray(targets, dtype=float)
    r = r.reshape(1, 3) if r.shape == (3,) else r
    r = _as_points(r, "targets")
    fle = float(fle_rms_mm)
    if not np.isfinite(fle) or fle < 0:
        raise ValueError(f"fle_rms_mm must be a finite non-negative number, got {fle_rms_mm!r}")
    n = x.shape[0]
    if n < 3:
        raise ValueError(f"TRE prediction needs at least 3 fiducials, got {n}")
    centroid = x.mean(axis=0)
    xc = x - centroid
    _check_spread(xc, "fiducial")
    # Principal axes = eigenvectors of the scatter matrix.
    _, vecs = np.linalg.eigh(xc.T @ xc)
    axes = vecs.T  # rows
    # Squared distance from axis k: |p|^2 - (p . u_k)^2, for p relative to the centroid.
    f2 = np.mean(np.sum(xc**2, axis=1)[:, None] - (xc @ axes.T) ** 2, axis=0)
    rc = r - centroid
    d2 = np.sum(rc**2, axis=1)[:, None] - (rc @ axes.T) ** 2
    tre2 = fle**2 / n * (1.0 + np.sum(d2 / f2, axis=1) / 3.0)
    return TrePrediction(
        tre_rms_mm=np.sqrt(tre2),
        fre_rms_mm=float(np.sqrt((1.0 - 2.0 / n) * fle**2)),
        fle_rms_mm=fle,
        principal_axes=axes,
        axis_rms_distance_mm=np.sqrt(f2),
        n_fiducials=n,
    )


# --------------------------------------------------------------------- pivot calibration
@dataclass(frozen=True, eq=False)
class PivotCalibrationResult:
    """Result of :func:`pivot_calibration`.

    Attributes
    ----------
    tip_in_tool_mm : ndarray, shape (3,)
        Tool tip in the tool (marker) coordinates, mm.
    pivot_in_tracker_mm : ndarray, shape (3,)
        The fixed pivot point in tracker coordinates, mm.
    residuals_mm : ndarray, shape (K,)
        Per pose, the distance between the tip mapped into the tracker,
        ``tool_to_tracker_k.apply(tip)``, and the pivot, mm.
    residual_rms_mm : float
        RMS of ``residuals_mm``.
    """

    tip_in_tool_mm: np.ndarray
    pivot_in_tracker_mm: np.ndarray
    residuals_mm: np.ndarray
    residual_rms_mm: float

    @property
    def n_poses(self) -> int:
        """Number of poses used."""
        return int(self.residuals_mm.shape[0])


def pivot_calibration(transforms: Sequence[RigidTransform]) -> PivotCalibrationResult:
    """Least-squares pivot calibration of a tracked tool.

    The tool tip rests in a fixed divot while the tool is rotated. For each pose ``k``
    (``tool_to_tracker_k = (R_k, p_k)``) the tip maps onto the pivot,
    ``R_k b_tip + p_k = b_pivot``; stacking ``[R_k  -I] [b_tip; b_pivot] = -p_k`` over
    all poses gives an overdetermined linear system solved in the least-squares sense.

    Parameters
    ----------
    transforms : sequence of RigidTransform (or 4x4 arrays)
        ``tool_to_tracker`` poses, mm, at least 3, rotated about at least two different
        axes.

    Raises
    ------
    ValueError
        Fewer than 3 poses, or poses that do not determine the tip (all rotations about a
        single axis or nearly equal): then the tip can slide along the common axis.

    Examples
    --------
    >>> tip = np.array([0.0, 0.0, 150.0])      # 150 mm along the tool's z axis
    >>> pivot = np.array([10.0, 20.0, -30.0])  # divot, tracker coordinates
    >>> poses = []
    >>> for rv in ([20, 0, 0], [-20, 0, 0], [0, 25, 0], [0, -15, 10], [10, 10, 0]):
    ...     rot = RigidTransform.from_rotvec_deg(rv)
    ...     poses.append(RigidTransform(rot.rotation, pivot - rot.rotation @ tip))
    >>> cal = pivot_calibration(poses)
    >>> (cal.tip_in_tool_mm.round(6) + 0.0).tolist(), cal.pivot_in_tracker_mm.round(6).tolist()
    ([0.0, 0.0, 150.0], [10.0, 20.0, -30.0])
    """
    mats = []
    for k, t in enumerate(transforms):
        if isinstance(t, RigidTransform):
            mats.append(t)
        else:
            mats.append(RigidTransform.from_matrix(np.asarray(t, dtype=float)))
    k = len(mats)
    if k < 3:
        raise ValueError(f"pivot calibration needs at least 3 poses, got {k}")
    a = np.zeros((3 * k, 6))
    rhs = np.zeros(3 * k)
    for i, t in enumerate(mats):
        a[3 * i:3 * i + 3, :3] = t.rotation
        a[3 * i:3 * i + 3, 3:] = -np.eye(3)
        rhs[3 * i:3 * i + 3] = -t.translation
    sv = np.linalg.svd(a, compute_uv=False)
    if sv[-1] < _PIVOT_RCOND * sv[0]:
        spread = max((mats[0].inverse() @ t).rotation_angle_deg for t in mats)
        raise ValueError(
            f"pivot calibration is degenerate: the {k} poses span {spread:.3g} deg of "
            f"rotation but not about two independent axes (condition "
            f"{sv[0] / max(sv[-1], 1e-300):.3g}); pivot the tool in two directions"
        )
    x, *_ = np.linalg.lstsq(a, rhs, rcond=None)
    tip, pivot = x[:3], x[3:]
    resid = np.array([np.linalg.norm(t.apply(tip) - pivot) for t in mats])
    return PivotCalibrationResult(
        tip_in_tool_mm=tip,
        pivot_in_tracker_mm=pivot,
        residuals_mm=resid,
        residual_rms_mm=float(np.sqrt(np.mean(resid**2))),
    )


# --------------------------------------------------------------------- ICP
@dataclass(frozen=True, eq=False)
class IcpResult:
    """Result of :func:`icp`.

    Attributes
    ----------
    transform : RigidTransform
        Source-to-target transform (mm) after the last iteration.
    rms_mm : float
        RMS closest-point distance of the (used) source points under ``transform``, mm.
    n_iterations : int
        Number of transform updates performed.
    converged : bool
        True when the RMS improved by less than ``tolerance_mm`` before
        ``max_iterations`` was reached. A converged ICP is at a *local* minimum: check
        ``rms_mm`` and the initial guess.
    rms_history_mm : ndarray
        Closest-point RMS before each update and, last, for the returned transform.
    n_matched : int
        Number of source points within ``max_correspondence_mm`` at the end (all of them
        when no limit is set).
    """

    transform: RigidTransform
    rms_mm: float
    n_iterations: int
    converged: bool
    rms_history_mm: np.ndarray
    n_matched: int


def icp(
    source_points,
    target_points_or_surface,
    init: RigidTransform | None = None,
    max_iterations: int = 100,
    tolerance_mm: float = 1e-5,
    max_correspondence_mm: float | None = None,
) -> IcpResult:
    """Rigid point-to-point iterative closest point (Besl & McKay 1992).

    Each iteration maps the source points with the current transform, pairs each with its
    nearest target point (KD-tree) and re-solves :func:`register_points` on all pairs
    (from the original source points, so errors do not accumulate).

    Parameters
    ----------
    source_points : (N, 3) array_like
        Points in the source space, mm (e.g. points digitised on the anatomy).
    target_points_or_surface : (M, 3) array_like or scipy.spatial.cKDTree
        The target surface as a dense point sampling (e.g. mesh vertices from the
        images), mm, or a prebuilt ``cKDTree`` of such points. The result cannot be more
        accurate than the sampling density.
    init : RigidTransform, optional
        Initial source-to-target guess (identity by default). ICP only finds the local
        minimum near it; names on ``init`` are kept on the result.
    max_iterations : int
        Maximum number of transform updates.
    tolerance_mm : float
        Stop when the RMS closest-point distance improves by less than this (mm).
    max_correspondence_mm : float, optional
        Ignore pairs farther apart than this (mm), to tolerate partial overlap.

    Examples
    --------
    A bumpy surface sampled at 5000 random points (mm); 200 of them, seen from a frame
    moved by 2 degrees and 1.6 mm, are registered back:

    >>> rng = np.random.default_rng(0)
    >>> xy = rng.uniform(-50, 50, (5000, 2))
    >>> surface = np.c_[xy, 8 * np.sin(xy[:, 0] / 13) * np.cos(xy[:, 1] / 11)]
    >>> truth = RigidTransform.from_rotvec_deg([1, -1, 1], [1.0, -1.0, 0.8])
    >>> inner = surface[np.abs(surface[:, :2]).max(axis=1) < 40][:200]
    >>> fit = icp(truth.inverse().apply(inner), surface)
    >>> fit.converged, fit.transform.is_close(truth, tol_mm=1e-6, tol_deg=1e-6)
    (True, True)
    """
    src = _as_points(source_points, "source_points")
    if isinstance(target_points_or_surface, cKDTree):
        tree = target_points_or_surface
        tgt = np.asarray(tree.data, dtype=float)
    else:
        tgt = _as_points(target_points_or_surface, "target_points_or_surface")
        tree = cKDTree(tgt)
    if len(src) < 3 or len(tgt) < 3:
        raise ValueError("icp needs at least 3 source and 3 target points")
    if max_iterations < 1:
        raise ValueError(f"max_iterations must be >= 1, got {max_iterations}")
    if not tolerance_mm >= 0:
        raise ValueError(f"tolerance_mm must be >= 0, got {tolerance_mm}")
    if max_correspondence_mm is not None and not max_correspondence_mm > 0:
        raise ValueError(f"max_correspondence_mm must be > 0, got {max_correspondence_mm}")
    transform = init if init is not None else RigidTransform.identity()
    names = (transform.source, transform.target)

    def match(t: RigidTransform):
        dist, idx = tree.query(t.apply(src))
        keep = np.ones(len(src), bool) if max_correspondence_mm is None else (
            dist <= max_correspondence_mm)
        if np.count_nonzero(keep) < 3:
            raise ValueError(
                f"icp: fewer than 3 source points within max_correspondence_mm="
                f"{max_correspondence_mm} of the target; improve init or raise the limit"
            )
        return float(np.sqrt(np.mean(dist[keep] ** 2))), idx, keep

    rms, idx, keep = match(transform)
    history = [rms]
    converged = False
    n_iter = 0
    while n_iter < max_iterations:
        fit = register_points(src[keep], tgt[idx[keep]])
        transform = fit.transform.with_names(*names)
        n_iter += 1
        new_rms, idx, keep = match(transform)
        history.append(new_rms)
        improvement = rms - new_rms
        rms = new_rms
        if abs(improvement) < tolerance_mm:
            converged = True
            break
    return IcpResult(
        transform=transform,
        rms_mm=rms,
        n_iterations=n_iter,
        converged=converged,
        rms_history_mm=np.array(history),
        n_matched=int(np.count_nonzero(keep)),
    )
