"""Did the frame move? New images against the window's pose, relative to their noise.

Robots move in steps and stop; tables drift slowly. The tracker keeps a window of
images it believes show the frame at one pose, and asks of every new image (and of the
last two together): do its tube centres, labelled by the window's pose, want another
pose?

What one image can tell
-----------------------
A z001 slice shows at most 7 centres, 14 in-plane numbers. Its own 6-DoF pose (the
single-image closed form) rests on the diagonal tubes' heights: the shift along the
slice normal and the tilts about in-plane axes are weakly determined by one slice,
the in-plane shift and the turn about the normal strongly. A slice near a tube's end, or
clipped, shows fewer tubes and determines fewer directions. So a new image is not
asked for a pose of its own; it is asked whether the part of its residual that a pose
change *could* explain is larger than noise (a generalised likelihood ratio test
restricted to the directions that image observes):

    r   = measured - predicted centres of the new image(s) at the window pose (mm, in-plane)
    J   = d r / d(pose)                      (the 6 parameters of :mod:`zframe.uncertainty`)
    S   = D + J Sigma J^T                    (D: centre noise; Sigma: the window pose's covariance)
    T   = r' S^-1 J (J' S^-1 J)^+ J' S^-1 r  (the pose change's share of r, whitened)

With the noise known, ``T`` is chi-squared with ``q = rank(J)`` degrees of freedom
when the frame did not move. The noise is measured from the window's own residuals
(:func:`zframe.uncertainty.pose_uncertainty`'s variance components: independent noise
of parallel and of diagonal tubes, plus the error shared by all centres of a tube, which
a new slice shares with the window), with ``nu`` degrees of freedom, so ``T / q`` is
compared with Fisher's F(q, nu) at the false-move probability ``alpha``: the model of
:mod:`zframe.consistency`'s change-point test, with the split placed in time.
A real frame that differs from its model shows larger residuals, and only a
correspondingly larger step counts; a noise-free phantom's are floored at
``noise_floor_mm``.

Two guards, each a named parameter: the move must survive leaving out any one centre
(a mislabelled or cut section is not a move; the statistic's smallest leave-one-out
value is tested), and the estimated pose change must reach ``min_step_mm`` (RMS
displacement of the frame's tube end points) or ``min_step_deg``.

Coordinates: poses frame -> LPS (mm); residuals in each slice's (u, v), mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import chdtrc, fdtrc  # scipy.stats' chi2.sf and f.sf, without their overhead

from ..geometry import FrameModel
from ..observations import Observations
from ..solving import ResidualModel, whitening
from ..transform import RigidTransform, rotation_angle_deg

__all__ = ["MotionParams", "MoveTest", "SplitTest", "test_move", "test_split"]


@dataclass(frozen=True)
class MotionParams:
    """Settings of the move test (units in each).

    Attributes
    ----------
    alpha : float
        Probability of calling one test on a still frame a move. Each image is tested
        once alone and once with the image before it: about ``2 alpha`` false moves per
        still image. 1e-4: one false move in some 5,000 images of a still frame (the
        bench study ``tracking`` measures the rate); a real step of 0.5 mm moves each
        centre by about ten times a phantom's centre noise, far beyond this level.
    min_step_mm : float
        Smallest pose change called a move, mm: RMS displacement of the frame's tube end
        points between the window's pose and the one the new image wants. 0.05 mm, a
        tenth of the smallest step the tracker must notice (0.5 mm): with noise-free
        images the test is exact enough to flag micrometres.
    min_step_deg : float
        The same for the rotation, degrees (0.05).
    noise_floor_mm : float
        Smallest centre noise SD assumed (mm, per in-plane coordinate): a noise-free
        phantom's residuals are micrometres, and a test against zero noise would call
        round-off a move. 0.005 mm is a hundredth of a 0.5 mm pixel.
    min_centres : int
        An image with fewer centres labelled by the window's pose says nothing about a
        move (3: fewer in-plane numbers than a rigid pose has).
    split_alpha : float
        Probability of calling a still window split (:func:`test_split`), over all the
        splits tried (Bonferroni). 1e-4, as ``alpha``.
    split_images : int
        The newest 1 ... ``split_images`` images are tried as the group after a move
        (7: a slab's worth; a step too small for one or two images to show is found
        once the images after it outweigh the noise, before they are a whole window).
    doubt_alpha : float or None
        An image that does not pass for a move (``p >= alpha``) but whose p-value is
        below this level *and* whose wanted pose change reaches ``doubt_step_mm`` (or
        ``doubt_step_deg``) is **in doubt** (:attr:`MoveTest.doubt`): the tracker does
        not vouch for the window's pose at it (no pose for that image; the next image
        and the pair test with it decide). 0.01 (100 ``alpha``): on a z003 frame in a
        15 deg oblique slab one image after a 0.5 deg tilt showed it at p = 6.3e-03 only
        (F = 5.9 on 6, 11 dof), wanting a pose 0.52 mm away; on a still frame an image
        wanting a pose that far away is rare at SNR 20 (none in the bench study
        ``tracking``), and at SNR 5 (``low-snr``) its p-value is mostly larger (0.047,
        0.014; one at 4.1e-03). None: no image is in doubt.
    doubt_step_mm : float
        Smallest wanted pose change (RMS displacement of the tube end points, mm) that
        puts an image in doubt: 0.25 mm, half the smallest step the tracker must notice
        (0.5 mm) and below the 0.3 mm a settled pose may be off at its image.
    doubt_step_deg : float
        The same for the rotation, degrees (0.25).
    harm_confidence : float or None
        A significant split (:func:`test_split`) is a move only when the larger group's
        own pose lies outside the window pose's confidence region of this level
        (:func:`zframe.consistency.outside_confidence`, the rule of
        :class:`zframe.consistency.ConsistencyParams`): within it, the window's pose and
        its uncertainty already cover the larger group's, and what the smaller group
        shows may be its own sections' error (an oblique slab's edge slice: on a still
        z003 frame in a 15 deg oblique slab the edge slice of a second pass wanted a pose
        0.072 mm / 0.054 deg away, F = 7.8, p = 5.4e-07). None: every significant split.
    """

    alpha: float = 1e-4
    min_step_mm: float = 0.05
    min_step_deg: float = 0.05
    noise_floor_mm: float = 0.005
    min_centres: int = 3
    split_alpha: float = 1e-4
    split_images: int = 7
    harm_confidence: float | None = 0.95
    doubt_alpha: float | None = 0.01
    doubt_step_mm: float = 0.25
    doubt_step_deg: float = 0.25

    def __post_init__(self):
        if not 0 < self.alpha < 0.5:
            raise ValueError(f"MotionParams.alpha must be in (0, 0.5), got {self.alpha!r}")
        for name in ("min_step_mm", "min_step_deg", "noise_floor_mm"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"MotionParams.{name} must be a finite number >= 0, got {v!r}")
        if int(self.min_centres) < 1:
            raise ValueError(f"MotionParams.min_centres must be >= 1, got {self.min_centres!r}")
        if not 0 < self.split_alpha < 0.5:
            raise ValueError(f"MotionParams.split_alpha must be in (0, 0.5), got {self.split_alpha!r}")
        if int(self.split_images) < 1:
            raise ValueError(f"MotionParams.split_images must be >= 1, got {self.split_images!r}")
        if self.harm_confidence is not None and not 0 < self.harm_confidence < 1:
            raise ValueError(f"MotionParams.harm_confidence must be in (0, 1) or None, got {self.harm_confidence!r}")
        if self.doubt_alpha is not None and not self.alpha <= self.doubt_alpha < 1:
            raise ValueError(f"MotionParams.doubt_alpha must be in [alpha, 1) or None, got {self.doubt_alpha!r}")
        for name in ("doubt_step_mm", "doubt_step_deg"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"MotionParams.{name} must be a finite number >= 0, got {v!r}")


@dataclass(frozen=True)
class MoveTest:
    """Result of :func:`test_move`.

    Attributes
    ----------
    moved : bool
        Significant at ``alpha`` (for every leave-one-centre-out subset) and at least the
        minimal step.
    evidence : bool
        The images had enough centres to be tested at all.
    statistic : float
        ``T / q`` (see the module docstring), the smallest over the leave-one-out subsets.
    q, nu : float
        Degrees of freedom: directions the images observe, and of the noise estimate.
    p_value : float
        Of ``statistic``.
    step_mm, step_deg : float
        Pose change the images want (all centres): RMS displacement of the tube end
        points (mm), rotation (degrees).
    n_centres : int
    doubt : bool
        Not a move, but not evidence of a still frame either: p below
        ``MotionParams.doubt_alpha`` and the wanted pose change at least
        ``doubt_step_mm`` / ``doubt_step_deg`` (a step one image shows too weakly to
        call). The window's pose is not vouched for at such an image.
    """

    moved: bool
    evidence: bool
    statistic: float = 0.0
    q: float = 0.0
    nu: float = float("inf")
    p_value: float = 1.0
    step_mm: float = 0.0
    step_deg: float = 0.0
    n_centres: int = 0
    doubt: bool = False

    def describe(self) -> str:
        if not self.evidence:
            return f"no evidence ({self.n_centres} centre(s))"
        return (f"{self.n_centres} centres want a pose {self.step_mm:.3f} mm / {self.step_deg:.3f} deg away "
                f"(F = {self.statistic:.1f} on {self.q:.0f}, {self.nu:.0f} dof, p = {self.p_value:.1e})")


def _step(frame: FrameModel, pose: RigidTransform, dx: np.ndarray) -> tuple[float, float]:
    """How far the pose ``dx`` undoes (``r + J dx = 0``: rotation vector about the LPS axes
    through the frame origin, rad, then a shift, mm) is from ``pose``: RMS displacement of
    the tube end points (mm) and the rotation (degrees), as
    :func:`zframe.consistency.pose_difference` measures two poses."""
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_rotvec(-np.asarray(dx[:3], float)).as_matrix() @ pose.rotation
    pts = np.vstack([frame.starts, frame.ends])
    d = pts @ (pose.rotation - rot).T + dx[3:]
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1)))), rotation_angle_deg(pose.rotation.T @ rot)


def _noise_variances(frame: FrameModel, obs: Observations, uncertainty, floor_mm: float) -> np.ndarray:
    """Per residual component (2 per centre): the variance of a centre coordinate that
    the window's residuals show (independent noise of its tube kind + shared tube error)."""
    noise = getattr(uncertainty, "noise_sd_mm", None) or {}
    tube_sd = float(getattr(uncertainty, "tube_sd_mm", 0.0) or 0.0)
    sd = {kind: float(noise.get(kind, noise.get("all", 0.0))) ** 2 + tube_sd**2 for kind in ("parallel", "diagonal")}
    parallel = np.array([t.is_parallel for t in frame.tubes], bool)[obs.tube]
    out = np.maximum(np.where(parallel, sd["parallel"], sd["diagonal"]), floor_mm**2)
    return np.repeat(out, 2)


def _residuals_and_jacobian(pose: RigidTransform, frame: FrameModel, obs: Observations):
    """In-plane residuals ``(N, 2)`` (mm) at ``pose`` and their Jacobian ``(N, 2, 6)``
    (:func:`zframe.solving.residual_jacobian`'s parameters), in one evaluation."""
    return ResidualModel(frame, obs).with_jacobian(pose.rotation, pose.translation, pose.translation)


def _gain(jw: np.ndarray, rw: np.ndarray) -> tuple[float, int, np.ndarray]:
    """Projection gain of ``rw`` on the columns of ``jw``, its rank, least-squares solution."""
    g, q, x = _gains(jw.T @ jw, jw.T @ rw)
    return float(g), int(q), x


def _gains(jtj: np.ndarray, jtr: np.ndarray):
    """``r' J (J'J)^+ J' r``, the rank of ``J`` and ``(J'J)^+ J' r`` from the normal
    equations; ``jtj`` (..., 6, 6) and ``jtr`` (..., 6) may be stacks (one per subset).
    Directions with an eigenvalue below 1e-14 of the largest are not observed (the
    square of the 1e-7 singular value ratio an SVD would use)."""
    lam, vec = np.linalg.eigh(jtj)
    top = lam[..., -1:]
    keep = lam > np.maximum(top, 1e-300) * 1e-14
    proj = np.einsum("...ji,...j->...i", vec, jtr)
    inv = np.where(keep, 1.0 / np.where(keep, lam, 1.0), 0.0)
    gain = np.sum(proj**2 * inv, axis=-1)
    sol = np.einsum("...ij,...j->...i", vec, proj * inv)
    return gain, keep.sum(axis=-1), sol


def test_move(frame: FrameModel, pose: RigidTransform, uncertainty, obs: Observations,
              params: MotionParams = MotionParams()) -> MoveTest:
    """Do the centres ``obs`` (new images, labelled by ``pose``) want another pose?

    Parameters
    ----------
    frame : FrameModel
    pose : RigidTransform
        The window's pose, frame -> LPS (mm).
    uncertainty : PoseUncertainty or None
        The window pose's uncertainty (covariance and measured noise); None: the pose is
        taken as exact and the noise as ``params.noise_floor_mm``.
    obs : Observations
        The new images' centres (LPS mm), labelled by ``pose``.
    params : MotionParams

    Returns
    -------
    MoveTest
    """
    n = len(obs)
    if n < params.min_centres:
        return MoveTest(False, False, n_centres=n)
    r, jac = _residuals_and_jacobian(pose, frame, obs)
    r, jac = r.ravel(), jac.reshape(-1, 6)
    d = _noise_variances(frame, obs, uncertainty, params.noise_floor_mm)
    cov = getattr(uncertainty, "covariance", None)
    s_mat = np.diag(d)
    if cov is not None and np.isfinite(cov).all():
        s_mat = s_mat + jac @ cov @ jac.T
    try:
        chol = np.linalg.cholesky(s_mat)
    except np.linalg.LinAlgError:
        chol = np.diag(np.sqrt(d))
    rw = np.linalg.solve(chol, r)
    jw = np.linalg.solve(chol, jac)
    gain, q, dx = _gain(jw, rw)
    if q == 0:
        return MoveTest(False, False, n_centres=n)
    nu = float(getattr(uncertainty, "dof", np.inf) or np.inf) if uncertainty is not None else np.inf
    nu = nu if np.isfinite(nu) and nu >= 1 else np.inf
    # Leave one centre out: the smallest statistic over the subsets (a move displaces
    # every centre; one cut or mislabelled section does not make one).
    stat = gain / q
    if n > params.min_centres:
        jw2, rw2 = jw.reshape(n, 2, 6), rw.reshape(n, 2)
        jtj_c = np.einsum("nki,nkj->nij", jw2, jw2)
        jtr_c = np.einsum("nki,nk->ni", jw2, rw2)
        g, qc, _ = _gains(jw.T @ jw - jtj_c, (jw.T @ rw) - jtr_c)
        stat = 0.0 if (qc == 0).any() else min(stat, float(np.min(g / qc)))
    p = float(chdtrc(q, stat * q)) if not np.isfinite(nu) else float(fdtrc(q, nu, stat))
    # The pose change the images want (r + J dx = 0 to first order).
    step_mm, step_deg = _step(frame, pose, dx)
    big = step_mm >= params.min_step_mm or step_deg >= params.min_step_deg
    moved = bool(p < params.alpha and big)
    doubt = (not moved and params.doubt_alpha is not None and p < params.doubt_alpha
             and (step_mm >= params.doubt_step_mm or step_deg >= params.doubt_step_deg))
    return MoveTest(moved, True, float(stat), float(q), nu, p, step_mm, step_deg, n, bool(doubt))


@dataclass(frozen=True)
class SplitTest:
    """Result of :func:`test_split`.

    Attributes
    ----------
    moved : bool
    first_after : int or None
        The first image (its ``group`` value) of the group that wants another pose.
    f_statistic, p_value, threshold_p : float
        Of the strongest split (its smallest leave-one-centre-out F when significant).
    step_mm, step_deg : float
        Pose change between the groups (tube end points RMS, mm; degrees).
    """

    moved: bool
    first_after: int | None = None
    f_statistic: float = 0.0
    p_value: float = 1.0
    threshold_p: float = 1.0
    step_mm: float = 0.0
    step_deg: float = 0.0

    def describe(self) -> str:
        return (f"the images from {self.first_after} on want a pose {self.step_mm:.3f} mm / {self.step_deg:.3f} deg "
                f"from the ones before (F = {self.f_statistic:.1f}, p = {self.p_value:.1e}, limit "
                f"{self.threshold_p:.1e})")


def test_split(frame: FrameModel, pose: RigidTransform, obs: Observations, group, params: MotionParams = MotionParams()
               ) -> SplitTest:
    """Do the newest images of a window want another pose than the older ones?

    The window's own change-point test in **time** order (the model of
    :func:`zframe.consistency.detect_motion`, which splits along the slab): for each of
    the newest ``params.split_images`` images as the first of the later group, the
    linearised gain of letting each group have its own pose, over the whitened
    residuals' own noise, is Fisher's F with ``q = p_A + p_B - 6`` and ``n - p_A - p_B``
    degrees of freedom (``p_g``: the directions group g observes; the later group may
    observe fewer than 6). The smallest p over the splits is compared with
    ``split_alpha`` / (splits tried). A significant split must survive leaving out any
    one centre, move the tube end points by ``min_step_mm`` (or turn by
    ``min_step_deg``), and put the larger group's own pose outside the window pose's
    ``harm_confidence`` region.

    Parameters
    ----------
    frame : FrameModel
    pose : RigidTransform
        The window's fitted pose (frame -> LPS, mm).
    obs : Observations
        The centres it was fitted to (inliers).
    group : (N,) int array_like
        Each centre's image, increasing with acquisition time (the image index).
    params : MotionParams
    """
    group = np.asarray(group)
    images = sorted(set(int(g) for g in group))
    none = SplitTest(False)
    if len(images) < 2 or len(obs) < 8:
        return none
    w = whitening(pose, frame, obs)
    r0, j0 = _residuals_and_jacobian(pose, frame, obs)
    rw2 = np.einsum("nij,nj->ni", w, r0)  # (N, 2) whitened residuals
    jw2 = np.einsum("nij,njk->nik", w, j0)  # (N, 2, 6)
    starts = images[-min(int(params.split_images), len(images) - 1):]
    jtj_c = np.einsum("nki,nkj->nij", jw2, jw2)  # per centre
    jtr_c = np.einsum("nki,nk->ni", jw2, rw2)
    rss_c = np.einsum("nk,nk->n", rw2, rw2)

    def f_tests(later: np.ndarray, keep=None):
        """Every split at once (the images from ``later[s]`` on as the later group; ``keep``
        (S, N): the centres each one uses): whether it can show a move at all (each group
        must determine a pose, degrees of freedom must be left), F, p, and the two
        groups' pose changes (least squares)."""
        b = group[None, :] >= later[:, None]  # (S, N)
        a = ~b
        if keep is not None:
            a, b = a & keep, b & keep
        m = np.concatenate([a, b]).astype(float)  # (2S, N): the earlier groups, then the later ones
        gains, ranks, sols = _gains((m @ jtj_c.reshape(len(group), 36)).reshape(-1, 6, 6), m @ jtr_c)
        n_s = len(later)
        ga, gb, pa, pb = gains[:n_s], gains[n_s:], ranks[:n_s].astype(int), ranks[n_s:].astype(int)
        q, dof = pa + pb - 6, 2 * (a.sum(1) + b.sum(1)) - pa - pb
        valid = (q >= 1) & (dof >= 1) & (pa >= 6)
        rss = m @ rss_c
        rss_split = np.maximum(rss[:n_s] + rss[n_s:] - ga - gb, 1e-30)
        with np.errstate(divide="ignore", invalid="ignore"):
            f_stat = ((ga + gb) / np.maximum(q, 1)) / (rss_split / np.maximum(dof, 1))
        p = np.where(valid, fdtrc(np.maximum(q, 1), np.maximum(dof, 1), np.where(valid, f_stat, 0.0)), np.nan)
        return valid, f_stat, p, sols[:n_s], sols[n_s:]

    later = np.array(starts, int)
    valid, f_all, p_all, da_all, db_all = f_tests(later)
    if not valid.any():
        return none
    threshold = params.split_alpha / int(valid.sum())
    best = int(np.flatnonzero(valid)[np.argmin(p_all[valid])])
    s_best, f_stat, p = int(later[best]), float(f_all[best]), float(p_all[best])
    d = db_all[best] - da_all[best]
    step_mm, step_deg = _step(frame, pose, d)
    if p >= threshold or not (step_mm >= params.min_step_mm or step_deg >= params.min_step_deg):
        return SplitTest(False, s_best, f_stat, p, threshold, step_mm, step_deg)
    # A move survives leaving out any one centre: every leave-one-out split at once.
    n = len(obs)
    keep = ~np.eye(n, dtype=bool)
    valid_c, f_c, p_c, _, _ = f_tests(np.full(n, s_best), keep)
    if not valid_c.all():
        return SplitTest(False, s_best, f_stat, p, threshold, step_mm, step_deg)
    worst = (f_stat, p)
    c = int(np.argmax(p_c))
    if p_c[c] > worst[1]:
        worst = (float(f_c[c]), float(p_c[c]))
    moved = worst[1] < threshold
    if moved and params.harm_confidence is not None:
        # Issue 23's harm rule (zframe.consistency): the larger group's own pose within the
        # window pose's confidence region is covered by that pose and its bound.
        from ..consistency import outside_confidence

        larger_is_later = int((group >= s_best).sum()) > int((group < s_best).sum())
        moved = outside_confidence(frame, obs, pose, db_all[best] if larger_is_later else da_all[best],
                                   params.harm_confidence)
    return SplitTest(bool(moved), s_best, worst[0], worst[1], threshold, step_mm, step_deg)
