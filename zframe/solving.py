"""Solve the frame pose (frame -> LPS) from tube-labelled centres in several slices.

Stage 4 of the pipeline: matched points -> pose. Three methods:

``single-image``
    The classic closed form per slice (Susil 1999, DiMaio 2007): a diagonal tube's
    crossing divides the segment between its two parallel neighbours in the ratio of
    its height along the frame, which gives the diagonals' frame coordinates; the
    parallel tubes' heights follow from the plane through the three diagonal points;
    a point registration gives the slice's pose. Poses are averaged over slices
    (positions by the mean, rotations by the chordal quaternion mean).
``line-fit``
    The seed paper's method: a least-squares 3D line per tube through its centres in
    all slices, then the pose that best maps the model's tube lines onto them.
``multi-slice``
    One least-squares fit of the 6-DoF pose to every detected centre at once. Each
    residual is measured where it was observed, in its own slice plane, against the
    point where the posed model tube crosses that plane; a robust loss and an
    explicit outlier rejection follow, started from the line fit.

All inputs and outputs are LPS millimetres unless a name says ``frame``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from .errors import SolveError
from .geometry import FrameModel, fit_line_3d
from .registration import register_points
from .transform import RigidTransform

__all__ = [
    "SOLVE_METHODS",
    "Observations",
    "SolveResult",
    "in_plane_residuals_mm",
    "predict_crossings_lps",
    "solve",
    "solve_line_fit",
    "solve_multi_slice",
    "solve_single_image",
]

SOLVE_METHODS = ("multi-slice", "line-fit", "single-image")


@dataclass(frozen=True)
class Observations:
    """Tube-labelled centres, one row per (slice, tube) detection, all in LPS mm.

    Attributes
    ----------
    slice_index : (N,) int
        Index of the slice in the volume.
    tube : (N,) int
        Index of the tube in the frame model.
    centre_lps : (N, 3)
        Measured centre (lies in its slice's centre plane).
    plane_point_lps : (N, 3)
        A point of the slice's centre plane.
    u_dir, v_dir : (N, 3)
        Unit in-plane axes of the slice (DICOM row and column directions).
    cov_uv : (N, 2, 2), optional
        Noise covariance of each centre in ``(u, v)``, mm^2 (from the detection).
    """

    slice_index: np.ndarray
    tube: np.ndarray
    centre_lps: np.ndarray
    plane_point_lps: np.ndarray
    u_dir: np.ndarray
    v_dir: np.ndarray
    cov_uv: np.ndarray | None = None

    @cached_property
    def normal(self) -> np.ndarray:
        """(N, 3) unit slice normals, ``u_dir x v_dir``."""
        n = np.cross(self.u_dir, self.v_dir)
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def __len__(self) -> int:
        return len(self.tube)

    def select(self, mask) -> Observations:
        m = np.asarray(mask)
        return Observations(
            self.slice_index[m], self.tube[m], self.centre_lps[m], self.plane_point_lps[m],
            self.u_dir[m], self.v_dir[m], None if self.cov_uv is None else self.cov_uv[m],
        )

    def with_tubes(self, tube) -> "Observations":
        """The same observations relabelled with other tube indices."""
        return Observations(self.slice_index, np.asarray(tube, int), self.centre_lps, self.plane_point_lps,
                            self.u_dir, self.v_dir, self.cov_uv)


@dataclass(frozen=True)
class SolveResult:
    """A pose and which observations it was fitted to.

    ``inliers`` marks the observations kept after outlier rejection (all of them for
    methods without rejection); ``per_slice`` holds the single-image poses by slice.
    """

    pose: RigidTransform
    inliers: np.ndarray
    method: str
    per_slice: dict | None = None
    notes: tuple[str, ...] = ()


# ---------------------------------------------------------------------- geometry


def _crossings(rot: np.ndarray, t: np.ndarray, starts_f, dirs_f, plane_pts, normals) -> np.ndarray:
    # Raw-array core of predict_crossings_lps (the solvers call it in their inner loops).
    starts = starts_f @ rot.T + t
    dirs = dirs_f @ rot.T
    denom = (dirs * normals).sum(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = ((plane_pts - starts) * normals).sum(1) / denom
    return starts + lam[:, None] * dirs


def _residuals_uv(rot, t, frame: FrameModel, obs: Observations) -> np.ndarray:
    return _ResidualModel(frame, obs)(rot, t)


class _ResidualModel:
    """In-plane residuals of fixed observations for any (rotation, translation).

    Precomputes everything that does not depend on the pose, because the optimizers
    evaluate it dozens of times per fit.
    """

    def __init__(self, frame: FrameModel, obs: Observations):
        self.starts = frame.starts[obs.tube]
        self.dirs = frame.directions[obs.tube]
        self.centres = obs.centre_lps
        self.planes = obs.plane_point_lps
        self.normals = obs.normal
        self.uv = np.stack([obs.u_dir, obs.v_dir], axis=1)  # (N, 2, 3)

    def __call__(self, rot, t) -> np.ndarray:
        d = self.centres - _crossings(rot, t, self.starts, self.dirs, self.planes, self.normals)
        return np.einsum("nij,nj->ni", self.uv, d)


def predict_crossings_lps(pose: RigidTransform, frame: FrameModel, obs: Observations) -> np.ndarray:
    """Where each observation's posed model tube crosses the observation's slice plane.

    Returns ``(N, 3)`` LPS points (NaN where the tube is parallel to the plane).
    """
    return _crossings(pose.rotation, pose.translation, frame.starts[obs.tube],
                      frame.directions[obs.tube], obs.plane_point_lps, obs.normal)


def in_plane_residuals_mm(pose: RigidTransform, frame: FrameModel, obs: Observations) -> np.ndarray:
    """Measured minus predicted centre, in each slice's ``(u, v)`` axes: ``(N, 2)`` mm."""
    return _residuals_uv(pose.rotation, pose.translation, frame, obs)


# ---------------------------------------------------------------------- single image


def _diagonal_neighbours(frame: FrameModel) -> dict[int, tuple[int, int]]:
    """For each diagonal tube, the parallel tubes through its start and end xy."""
    out = {}
    par = [(i, t) for i, t in enumerate(frame.tubes) if t.is_parallel]
    for i, t in enumerate(frame.tubes):
        if t.is_parallel:
            continue
        a = [j for j, p in par if np.allclose(p.start[:2], t.start[:2], atol=1e-6)]
        b = [j for j, p in par if np.allclose(p.start[:2], t.end[:2], atol=1e-6)]
        if a and b:
            out[i] = (a[0], b[0])
    return out


def _single_slice_pose(frame: FrameModel, tubes: np.ndarray, centres: np.ndarray, neigh) -> RigidTransform:
    where = {int(t): c for t, c in zip(tubes, centres)}
    frame_pts, image_pts = [], []
    for d, (a, b) in neigh.items():
        if d not in where or a not in where or b not in where:
            continue
        pa, pb, pd = where[a], where[b], where[d]
        ab = pb - pa
        t = float((pd - pa) @ ab / (ab @ ab))
        tube = frame.tubes[d]
        frame_pts.append(tube.start + t * (tube.end - tube.start))
        image_pts.append(pd)
    if len(frame_pts) < 3:
        raise SolveError("single-image needs every diagonal tube and both its neighbours in the slice")
    fp = np.array(frame_pts)
    # Heights of the parallel tubes from the plane through the diagonal points.
    a_mat = np.column_stack([fp[:, 0], fp[:, 1], np.ones(len(fp))])
    coef, *_ = np.linalg.lstsq(a_mat, fp[:, 2], rcond=None)
    for i, tube in enumerate(frame.tubes):
        if tube.is_parallel and i in where:
            x, y = tube.start[:2]
            frame_pts.append(np.array([x, y, coef[0] * x + coef[1] * y + coef[2]]))
            image_pts.append(where[i])
    return register_points(np.array(frame_pts), np.array(image_pts)).transform


def solve_single_image(frame: FrameModel, obs: Observations) -> SolveResult:
    """The classic single-image closed form per slice, averaged over slices."""
    neigh = _diagonal_neighbours(frame)
    if not neigh:
        raise SolveError(f"frame {frame.name}: no diagonal with parallel neighbours; single-image cannot work")
    poses = {}
    for k in np.unique(obs.slice_index):
        m = obs.slice_index == k
        try:
            poses[int(k)] = _single_slice_pose(frame, obs.tube[m], obs.centre_lps[m], neigh)
        except SolveError:
            continue
    if not poses:
        raise SolveError("no slice shows all diagonals with their neighbours; single-image cannot solve")
    rots = Rotation.from_matrix(np.array([p.rotation for p in poses.values()]))
    mean_rot = rots.mean().as_matrix()
    mean_t = np.mean([p.translation for p in poses.values()], axis=0)
    used = np.isin(obs.slice_index, list(poses))
    return SolveResult(RigidTransform(mean_rot, mean_t), used, "single-image", poses)


# ---------------------------------------------------------------------- line fit


def _fit_tube_lines(obs: Observations) -> dict[int, tuple[np.ndarray, np.ndarray, int]]:
    lines = {}
    for t in np.unique(obs.tube):
        m = obs.tube == t
        if len(np.unique(obs.slice_index[m])) < 2:
            continue
        c, d = fit_line_3d(obs.centre_lps[m])
        lines[int(t)] = (c, d, int(m.sum()))
    return lines


def _line_points_at_slices(lines, obs: Observations):
    """Fitted lines evaluated at their slices' planes: the line-fit's denoised points."""
    tubes, pts = [], []
    n = obs.normal
    for i in range(len(obs)):
        t = int(obs.tube[i])
        if t not in lines:
            continue
        c, d, _ = lines[t]
        lam = ((obs.plane_point_lps[i] - c) @ n[i]) / (d @ n[i])
        tubes.append(t)
        pts.append(c + lam * d)
    return np.array(tubes, int), np.array(pts).reshape(-1, 3)


def _point_to_line_residuals(rot, t, starts_f, dirs_f, pts):
    starts = starts_f @ rot.T + t
    dirs = dirs_f @ rot.T
    d = pts - starts
    return d - (d * dirs).sum(1)[:, None] * dirs


def _params_to_rt(x, base: RigidTransform, centre_frame):
    # Small update about the frame centre: pose(p) = dR R0 (p - c) + R0 c + t0 + dt.
    # Raw arrays: this runs in the optimizers' inner loops.
    rot = _rodrigues(x[:3]) @ base.rotation
    c_lps = base.rotation @ centre_frame + base.translation
    return rot, c_lps + x[3:] - rot @ centre_frame


def _rodrigues(w) -> np.ndarray:
    """Rotation matrix of a rotation vector (radians); hand-written as scipy's object
    construction costs more than the whole residual evaluation in the inner loop."""
    theta = float(np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]))
    k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-8:
        return np.eye(3) + k + 0.5 * (k @ k)
    return np.eye(3) + (np.sin(theta) / theta) * k + ((1.0 - np.cos(theta)) / theta**2) * (k @ k)


def _pose_from_params(x, base: RigidTransform, centre_frame) -> RigidTransform:
    rot, t = _params_to_rt(x, base, centre_frame)
    return RigidTransform(rot, t)


def solve_line_fit(frame: FrameModel, obs: Observations, orientation: int = 1) -> SolveResult:
    """The seed paper's method: fit a 3D line per tube, then the pose mapping model lines
    onto them (directions by a rotation fit, then point-to-line least squares)."""
    lines = _fit_tube_lines(obs)
    if len(lines) < 3 or all(frame.tubes[t].is_parallel for t in lines):
        raise SolveError("line-fit needs at least 3 tubes, one of them diagonal, seen in 2+ slices")
    normal = obs.normal[0]
    model_dirs, image_dirs = [], []
    for t, (_, d, _) in lines.items():
        m = frame.directions[t]
        # Orient the fitted direction like the model's (frame +z along +-normal).
        if np.sign(d @ normal) != orientation * np.sign(m[2] or 1.0):
            d = -d
        model_dirs.append(m)
        image_dirs.append(d)
    md, idr = np.array(model_dirs), np.array(image_dirs)
    # A centred, symmetric point set: the registration then fits the rotation alone.
    rot = register_points(np.vstack([md, -md]), np.vstack([idr, -idr])).transform.rotation
    tubes, pts = _line_points_at_slices(lines, obs)
    dirs = frame.directions[tubes] @ rot.T
    proj = np.eye(3)[None] - dirs[:, :, None] * dirs[:, None, :]
    rhs = np.einsum("nij,nj->ni", proj, pts - frame.starts[tubes] @ rot.T)
    t, *_ = np.linalg.lstsq(proj.reshape(-1, 3), rhs.reshape(-1), rcond=None)
    base = RigidTransform(rot, t)
    centre = frame.centre

    starts_f, dirs_f = frame.starts[tubes], frame.directions[tubes]

    def fun(x):
        return _point_to_line_residuals(*_params_to_rt(x, base, centre), starts_f, dirs_f, pts).ravel()

    sol = least_squares(fun, np.zeros(6), method="lm", xtol=1e-12, ftol=1e-12)
    pose = _pose_from_params(sol.x, base, centre)
    return SolveResult(pose, np.isin(obs.tube, list(lines)), "line-fit")


# ---------------------------------------------------------------------- multi-slice


def _shape_weights(pose: RigidTransform, frame: FrameModel, obs: Observations, power: float = 0.5):
    """Per-observation 2x2 maps from an in-plane residual (u, v) to a whitened one.

    A tube crossing the slice at angle ``theta`` to the normal leaves an elliptical
    section, ``1 / cos(theta)`` longer along the tube's in-plane direction. The
    intensity-moment centre's noise scales with the section's extent over the square
    root of its area, so along the tube it grows like ``cos(theta) ** -power`` and across
    it shrinks like ``cos(theta) ** power`` with ``power = 1/2``. Weighting each residual
    component by the inverse makes the least-squares fit the maximum-likelihood one.
    """
    dirs = pose.apply_vector(frame.directions[obs.tube])
    n = obs.normal
    cos_t = np.abs((dirs * n).sum(1)).clip(0.2, 1.0)
    ip = dirs - (dirs * n).sum(1)[:, None] * n
    norm = np.linalg.norm(ip, axis=1)
    along = np.where(norm[:, None] > 1e-9, ip / np.maximum(norm, 1e-12)[:, None], obs.u_dir)
    across = np.cross(n, along)
    # Rows: whitened components = diag(w) @ [along; across] expressed in (u, v).
    basis = np.stack([np.stack([(along * obs.u_dir).sum(1), (along * obs.v_dir).sum(1)], 1),
                      np.stack([(across * obs.u_dir).sum(1), (across * obs.v_dir).sum(1)], 1)], 1)
    w = np.stack([cos_t**power, cos_t**-power], 1)
    return basis * w[:, :, None]


def _noise_weights(obs: Observations):
    """Whitening maps from the detections' own centre covariances, or ``None``.

    Scaled to a median of one, so residuals keep their millimetre size (the robust
    loss scale and the outlier threshold stay in mm); only the relative trust between
    centres and directions changes.
    """
    cov = obs.cov_uv
    if cov is None or not np.isfinite(cov).all():
        return None
    tr = np.trace(cov, axis1=1, axis2=2)
    if not (tr > 0).all():
        return None
    cov = cov + (1e-6 * np.median(tr)) * np.eye(2)  # keep every matrix invertible
    try:
        a = np.linalg.cholesky(np.linalg.inv(cov))  # inv(C) = L L^T  ->  |L^T r|^2 = r^T inv(C) r
    except np.linalg.LinAlgError:
        return None
    return np.transpose(a, (0, 2, 1)) * np.sqrt(np.median(tr) / 2.0)


def solve_multi_slice(
    frame: FrameModel,
    obs: Observations,
    init: RigidTransform,
    robust_scale_mm: float = 0.2,
    outlier_mm: float | None = None,
    shape_weighting: bool = True,
) -> SolveResult:
    """Fit the pose to all centres at once, residuals in each centre's own slice plane.

    Residuals are whitened by the section's shape (:func:`_shape_weights`, computed at
    the starting pose) unless ``shape_weighting`` is false. A soft-L1 loss (scale
    ``robust_scale_mm``) keeps a few bad centres from pulling the fit; then centres
    farther than ``outlier_mm`` (default: 5 robust sigmas of the residual norm, at
    least 0.5 mm) are dropped and the fit is repeated with plain least squares on the
    rest, so that the final estimate is the maximum-likelihood one for Gaussian noise.
    """
    centre = frame.centre
    weights = None
    if shape_weighting:
        weights = _noise_weights(obs)
        if weights is None:
            weights = _shape_weights(init, frame, obs)

    def fun(x, model, w):
        r = model(*_params_to_rt(x, init, centre))
        if w is not None:
            r = np.einsum("nij,nj->ni", w, r)
        return r.ravel()

    sol = least_squares(fun, np.zeros(6), args=(_ResidualModel(frame, obs), weights), loss="soft_l1",
                        f_scale=robust_scale_mm, xtol=1e-10, ftol=1e-10)
    pose = _pose_from_params(sol.x, init, centre)
    r = np.linalg.norm(in_plane_residuals_mm(pose, frame, obs), axis=1)
    if outlier_mm is None:
        sigma = float(np.median(r)) / np.sqrt(np.log(4.0))  # Rayleigh: median = sigma sqrt(ln 4)
        outlier_mm = max(5.0 * sigma, 0.5)
    inliers = r <= outlier_mm
    notes = []
    if inliers.sum() < len(r):
        notes.append(f"{int((~inliers).sum())} centre(s) rejected as outliers (> {outlier_mm:.2f} mm)")
    if inliers.sum() >= 6:
        sub = obs.select(inliers)
        w_sub = None if weights is None else weights[inliers]
        sol = least_squares(fun, sol.x, args=(_ResidualModel(frame, sub), w_sub), method="lm",
                            xtol=1e-12, ftol=1e-12)
        pose = _pose_from_params(sol.x, init, centre)
    return SolveResult(pose, inliers, "multi-slice", notes=tuple(notes))


def _robust_start(frame: FrameModel, obs: Observations, candidates: list[RigidTransform]) -> RigidTransform:
    """The candidate pose with the smallest median in-plane residual over all centres.

    A single mislabelled slice can throw the line fit (which has no outlier handling)
    far off; the per-slice closed forms are then usually still right. The median
    ignores the bad slice's centres whichever pose it is judged against.
    """
    model = _ResidualModel(frame, obs)
    scores = [float(np.median(np.linalg.norm(model(p.rotation, p.translation), axis=1))) for p in candidates]
    return candidates[int(np.argmin(scores))]


def solve(frame: FrameModel, obs: Observations, method: str = "multi-slice", orientation: int = 1) -> SolveResult:
    """Dispatch to a method by name (see module docstring).

    ``multi-slice`` starts from the best (smallest median residual) of the line fit,
    the averaged single-image pose and each slice's own single-image pose.
    """
    if method not in SOLVE_METHODS:
        raise ValueError(f"method must be one of {SOLVE_METHODS}, got {method!r}")
    if method == "single-image":
        return solve_single_image(frame, obs)
    n_slices = len(np.unique(obs.slice_index))
    if method == "line-fit":
        if n_slices < 2:
            raise SolveError("line-fit needs at least 2 slices")
        return solve_line_fit(frame, obs, orientation)
    candidates = []
    errors = []
    if n_slices >= 2:
        try:
            candidates.append(solve_line_fit(frame, obs, orientation).pose)
        except (SolveError, np.linalg.LinAlgError, ValueError) as exc:
            errors.append(str(exc))
    try:
        single = solve_single_image(frame, obs)
        candidates.append(single.pose)
        candidates.extend(single.per_slice.values())
    except SolveError as exc:
        errors.append(str(exc))
    if not candidates:
        raise SolveError("; ".join(errors))
    return solve_multi_slice(frame, obs, _robust_start(frame, obs, candidates))
