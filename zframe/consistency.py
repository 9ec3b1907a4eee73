"""Did the frame move between slices? A change-point test on the fit's residuals.

Stage 6 of the pipeline: a fitted pose and its centres -> whether two groups of
slices want different poses.

The slices are taken in order along the slice normal (acquisition order for
sequential scans). For every split into the slices before and after a point, the
pose is allowed to differ between the two groups. Linearised at the common fit (the
whitened Jacobian ``J`` of the in-plane residuals ``r``,
:func:`zframe.solving.residual_jacobian`), each group's own best
correction is the least-squares solution of ``J_g d = r_g``, and the fit improves by
``dRSS = sum_g r_g' H_g r_g`` (``H_g`` the projection onto ``J_g``'s columns). Under no
motion and Gaussian noise of the size the residuals themselves show,

    F = (dRSS / q) / (RSS_split / (n - p_A - p_B))

follows Fisher's F distribution with ``q = p_A + p_B - 6`` and ``n - p_A - p_B``
degrees of freedom (``p_g`` the rank of ``J_g``, ``n`` the number of residual
components). The largest F over the splits is compared with the F quantile at the
false-alarm probability ``alpha / (number of splits)`` (Bonferroni). The noise scale is
the fit's own: on a real scan whose frame differs from its model by a few tenths of a
millimetre the residuals are larger and only a correspondingly larger step counts.

That F test holds for independent noise of one scale. The shipped null
(``ConsistencyParams.error_model``, :class:`_ErrorModel`) is the residuals' measured
error model instead, the variance components of :mod:`zframe.uncertainty` (noise per tube
kind, an offset and a drift shared by a tube's centres) estimated from the split fit's
own residuals (so that a move does not inflate them), with the split gain's mean and
variance under it and a Satterthwaite ``F(nu1, nu2)``: it reduces to the F test above
for one independent scale.

Only splits whose two groups each determine a full pose (Jacobian rank 6) are tested:
a slice or two at the slab's end with a couple of centres cannot tell a move from a
biased section (an air pocket at a tube's end). A significant split is reported as
motion when the smaller group pulls the common pose by at least ``min_effect_mm`` /
``min_effect_deg`` away from the larger group's own pose (whatever the smaller group's
centres are made of, the reported pose would not be the larger group's), or when its
pose change is at least ``min_effect_se`` times its delete-one-centre
jackknife standard error (a move survives leaving any centre out; a few biased
sections do not), and the two groups' poses differ by at
least ``min_effect_mm`` at the frame's tubes (RMS displacement of the tube end points)
or ``min_effect_deg``: the test is exact enough on clean phantoms to flag a micrometre.
The pull counts only when the larger group's own pose lies outside the common pose's
``harm_confidence`` region (:func:`zframe.uncertainty.pose_uncertainty` on the same
centres): within it, the reported pose and its bound already cover the larger group's.

A frame that moves steadily while a sequential series is acquired makes no two groups:
slice after slice, every tube's centre is displaced alike (a shear along the slab, which
the common pose partly takes up as a tilt: for the parallel tubes a shear and a tilt are
the same, the diagonals tell them apart). The error model's per-tube drift along the
slab, free for each tube, absorbs such a shear as "systematic error" and the bound widens
instead. So a second alternative is tested (``ConsistencyParams.slice_shift``): every
slice's centres displaced together, in-plane shift and turn of the slice's centres
alike, against the same null; what one tube's fill or section shape does moves that
tube's centres alone and weighs on it only through that tube. It must hold with any one
slice left out (the sections of one slice may share an error of their own, a tube end or
an air pocket, which the pose's slice jackknife covers) and displace some slice by
``min_effect_mm``; it is then a **drift**, refused without keeping a group. What it
cannot see: a move along the slice normal or a tilt, which displaces the slices' centres
differently tube by tube (the step splits test those); a still frame whose images shift
slice by slice (a scanner's frequency drift) looks the same and is refused too, rightly:
no one pose fits those images.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial

import numpy as np
from .scipy_ufuncs import fdtrc  # the F distribution's upper tail (scipy.stats.f.sf)

from .geometry import FrameModel
from .observations import Observations
from .robust import Estimator, RobustFit
from .slices import slice_ranges
from .solving import ResidualModel, _cross, whitening
from .transform import RigidTransform, rotation_angle_deg

__all__ = ["ConsistencyParams", "MotionTest", "detect_motion", "keep_larger_group", "pose_difference",
           "outside_confidence", "rejected_group_note"]


@dataclass(frozen=True)
class ConsistencyParams:
    """Motion test settings.

    Attributes
    ----------
    alpha : float
        Family-wise probability of calling a still frame moved (Bonferroni over the
        splits). 1e-6: this test may refuse a pose, so it must almost never fire on
        noise alone.
    min_effect_mm : float
        Smallest pose change between the groups reported as motion: RMS displacement of
        the tube end points, mm.
    min_effect_deg : float
        The same for the rotation between the groups, degrees.
    min_effect_se : float
        The pose change must also be this many times its delete-one-centre jackknife
        standard error: a move displaces every centre after it, so it survives leaving
        any one centre out, while a difference made by a few biased sections (an air
        pocket at a tube's end, a section cut by the slab's edge) does not.
    keep_larger_fraction : float or None
        When a split is found and one group holds at least this share of the centres
        (and shows no split itself), localization reports that group's pose with a
        warning naming the slices left out, rather than failing: it is a true pose of
        the frame either way (if the frame moved, the pose of most of the scan; if the
        other group's sections are biased, the better one). None: always fail.
    min_centres : int
        Fewest centres for which a split is tested at all: two groups that each
        determine a pose need at least 2 x 4 centres.
    group_min_centres : int
        Slices whose centres the fit rejected all are fitted on their own (to say how
        far their pose is from the others') when they hold at least this many centres...
    group_min_share : float
        ...and their own fit keeps at least this share of them.
    error_model : bool
        The null distribution of a split from the residuals' measured error model (the
        variance components of :mod:`zframe.uncertainty`: noise per tube kind, errors a
        tube's centres share), not from independent noise of one scale: on still
        clinical-look frames the latter called 1e-6-level splits in about a fifth of
        them (errors a tube's centres share are no move). False: the classical F test.
    slice_shift : bool
        Also test the alternative that every slice's centres are displaced together, all
        tubes alike (an in-plane shift and turn per slice, whatever their pattern along
        the slab: a ramp, a step, a ramp that wraps round between two passes), against
        the same null (:func:`_coherent_test`); a frame that moves steadily while the
        series is acquired shows so, and issue 23's error model, whose per-tube drift
        along the slab is free for each tube, absorbs it into a wider bound instead (on
        the tracking study's ramp windows 48 of 48 were called ok, 6 beyond their own
        bound). Found so (significant for every choice of one slice left out, and a
        slice displaced by ``min_effect_mm``), it is a drift: refused, no group kept.
        False: issue 23's test.
    shift_min_centres : int
        Fewest centres of a slice for its own shift and turn (3: two fix a shift and a
        turn exactly, leaving the slice nothing to test).
    shift_each_slice_out : bool
        The drift must stay significant with any one slice left out (True). False skips
        that check (a refit of the error model per slice): what
        :func:`zframe.motion_evidence.confirm_motion` does when it retests a found drift
        without some tubes, where the retest only decides whether the drift can be
        cleared; without the check the drift's p is smaller, so clearing it gets harder,
        never easier (a refused drifting window cost about 1 s of CPU with it).
    harm_confidence : float or None
        A significant split that is not a robust move (``min_effect_se``) counts as
        motion through its pull on the common pose only when the larger group's own
        pose lies outside the common pose's confidence region of this level (its
        covariance from :func:`zframe.uncertainty.pose_uncertainty`, slices' jackknife
        included): within it, the pose and its reported uncertainty already cover the
        larger group's pose (on still clinical-look frames a slice or a few at the
        slab's end, whose sections a tube end or an air pocket biases, pulled the pose
        by 0.04-0.08 mm and were called moved). None: any pull of ``min_effect_mm`` /
        ``min_effect_deg``.
    """

    alpha: float = 1e-6
    min_effect_mm: float = 0.05
    min_effect_deg: float = 0.05
    min_effect_se: float = 4.0
    keep_larger_fraction: float | None = 0.6
    min_centres: int = 8
    group_min_centres: int = 4
    group_min_share: float = 0.7
    error_model: bool = True
    harm_confidence: float | None = 0.95
    slice_shift: bool = True
    shift_min_centres: int = 3
    shift_each_slice_out: bool = True


@dataclass(frozen=True)
class MotionTest:
    """Result of :func:`detect_motion`.

    Attributes
    ----------
    moved : bool
        A split is significant and large enough.
    split_after : int or None
        The last slice (volume index) of the first group of the strongest split.
    first_group, second_group : tuple of int
        Slice indices on either side of it.
    f_statistic, p_value : float
        Of the strongest split (p before the Bonferroni factor).
    threshold_p : float
        ``alpha / number of splits``.
    effect_mm, effect_deg : float
        Pose change between the groups (see :class:`ConsistencyParams`).
    effect_se_mm : float
        Its delete-one-centre jackknife standard error, mm.
    pull_mm, pull_deg : float
        How far the larger group's own pose is from the common fit (the smaller group's
        pull on the reported pose), mm at the tube ends / degrees.
    """

    moved: bool
    split_after: int | None
    first_group: tuple
    second_group: tuple
    f_statistic: float
    p_value: float
    threshold_p: float
    effect_mm: float
    effect_deg: float
    effect_se_mm: float = 0.0
    pull_mm: float = 0.0
    pull_deg: float = 0.0
    kind: str = "step"
    slice_shift_mm: tuple = ()
    displaced: tuple = ()

    def describe(self) -> str:
        if self.kind == "drift":
            shown = list(self.displaced) or [k for k, _ in self.slice_shift_mm]
            each = ", ".join(f"{k}: {d:.2f}" for k, d in self.slice_shift_mm)
            return (f"slices {slice_ranges(shown)} are displaced together, every tube alike, by up to "
                    f"{self.effect_mm:.2f} mm from the pose the series as a whole gives (mm per slice, {each}; "
                    f"F = {self.f_statistic:.1f}, p = {self.p_value:.1e}, limit {self.threshold_p:.1e}): the frame "
                    "moved while the series was acquired (one tube's fill or section shape does not move the "
                    "others), so no one pose fits it; `zframe track` follows a moving frame image by image")
        if self.split_after is None:
            return "no split tested (fewer than 2 slices)"
        a, b = self.first_group, self.second_group
        return (f"slices {slice_ranges(a)} and {slice_ranges(b)} want poses {self.effect_mm:.2f} mm / {self.effect_deg:.2f} deg "
                f"apart ({'SE %.2f mm; ' % self.effect_se_mm if np.isfinite(self.effect_se_mm) else ''}they pull the common pose {self.pull_mm:.2f} mm / "
                f"{self.pull_deg:.2f} deg; F = {self.f_statistic:.1f}, p = {self.p_value:.1e}, limit "
                f"{self.threshold_p:.1e})")


def _projection_gain(j: np.ndarray, r: np.ndarray, basis: bool = False):
    """``r' H r`` for the projection H onto the column space of j, its rank, and the
    least-squares solution (and, with ``basis``, an orthonormal basis of that space)."""
    if j.shape[0] == 0:
        out = (0.0, 0, np.zeros(j.shape[1]))
        return out + (np.zeros((0, 0)),) if basis else out
    u, s, vt = np.linalg.svd(j, full_matrices=False)
    keep = s > s.max() * 1e-8 if s.size and s.max() > 0 else np.zeros(0, bool)
    u, s, vt = u[:, keep], s[keep], vt[keep]
    proj = u.T @ r
    sol = vt.T @ (proj / s)
    out = (float(proj @ proj), int(keep.sum()), sol)
    return out + (u,) if basis else out


#: The motion test estimates its splits' nulls together (stacked products), in stacks of
#: at most this many bytes per ``2N x 2N`` matrix (each split's ``M E M``, a few of them
#: alive at a time): all of a short slab's splits at once, one by one on a long slab with
#: many centres, so that the test's memory stays that of one split (issue 21: a
#: localization allocates less than a float64 copy of its volume).
_STACK_BYTES = 1 << 19


@dataclass(frozen=True, eq=False)
class _ErrorModel:
    """The residuals' error covariance as :mod:`zframe.uncertainty` measures it (its
    variance components: independent noise per tube kind, an error shared by a tube's
    centres, one growing along the slab), for the null distribution of a split.

    A still frame's split gain is ``g = r^T P r`` (``P`` the projection onto the two
    groups' own pose corrections beyond the common one), ``r = M e``. With ``e`` of
    covariance ``E = sum_k s_k C_k``, ``E[g] = tr(B^T E B)`` and ``var g = 2 tr((B^T E
    B)^2)`` (``B = M U``, ``U`` an orthonormal basis of the groups' Jacobian columns), so
    ``g / E[g]`` is about ``chi2(nu1) / nu1`` (Satterthwaite, ``nu1 = 2 E[g]^2 / var g``);
    the scales are estimated, with ``nu2`` degrees of freedom of their own (from the
    variance components' covariance), so the test is ``F(nu1, nu2)``. With independent
    noise of one scale this is the classical F test of the module docstring (``nu1 = q``);
    with errors that a tube's centres share, it no longer mistakes them for a move (a
    per-tube offset pulls the two groups' poses apart by different amounts, since the
    groups see the tubes at different places).
    """

    q: np.ndarray
    components: list
    r: np.ndarray

    @classmethod
    def of(cls, frame: FrameModel, obs: Observations, w: np.ndarray, r: np.ndarray, j: np.ndarray) -> _ErrorModel:
        from .uncertainty import ComponentSet, error_components

        components = ComponentSet(error_components(frame, obs, w))
        return cls(np.linalg.qr(j)[0], components, r)

    def split_basis(self, in_a: np.ndarray, ua: np.ndarray, ub: np.ndarray) -> np.ndarray:
        """The orthonormal columns of one split's alternative (rows ``in_a`` in the first
        group; ``ua``, ``ub`` orthonormal bases of the groups' Jacobian columns, in their
        own rows), for :meth:`test_many`."""
        n = len(in_a)
        u = np.zeros((n, ua.shape[1] + ub.shape[1]))
        u[in_a, :ua.shape[1]] = ua
        u[~in_a, ua.shape[1]:] = ub
        return u

    def test(self, gain: float, u: np.ndarray) -> tuple[float, float]:
        """``(g / E[g], p)`` of the gain ``g = r^T P r`` of any alternative whose
        corrections span the orthonormal columns ``u`` (the common pose's among them)."""
        return self.test_many([gain], u[None])[0]

    def test_many(self, gains, u: np.ndarray) -> list[tuple[float, float]]:
        """:meth:`test` of ``S`` alternatives of as many columns each at once (``u``
        ``(S, 2N, m)``), each result the same, bit for bit, as alone; in stacks of at
        most :data:`_STACK_BYTES` per ``2N x 2N`` matrix."""
        n_rows = u.shape[-2]
        step = max(1, _STACK_BYTES // (8 * n_rows * n_rows))
        if len(u) > step:
            return [t for i in range(0, len(u), step) for t in self.test_many(gains[i:i + step], u[i:i + step])]
        from .uncertainty import variance_components

        ut = np.swapaxes(u, -1, -2)
        b = u - self.q @ (self.q.T @ u)
        # The scales from the split fit's own residuals (what is left when each group has
        # its own pose): a move between the groups does not inflate them.
        left = self.r - (u @ (ut @ self.r)[..., None])[..., 0]
        scales, scale_cov = variance_components(left, u, self.components)
        bt = np.swapaxes(b, -1, -2)
        terms = np.stack([bt @ c.times(b) for c in self.components], axis=1)  # (S, K, m, m)
        t = np.trace(terms, axis1=-2, axis2=-1)  # (S, K)
        beb = sum(scales[:, k, None, None] * terms[:, k] for k in range(len(self.components)))
        beb2 = np.sum(beb * beb, axis=(-2, -1))
        out = []
        for gain, sc, cov, ts, b2 in zip(gains, scales, scale_cov, t, beb2.tolist()):
            mean = float(sc @ ts)
            if mean <= 0:
                out.append((float("inf"), 0.0))
                continue
            nu1 = 2.0 * mean**2 / max(2.0 * b2, 1e-300)  # var g = 2 tr((B^T E B)^2)
            var_mean = float(ts @ cov @ ts)
            nu2 = 2.0 * mean**2 / var_mean if var_mean > 0 else 1e6
            f_stat = gain / mean
            out.append((f_stat, float(fdtrc(nu1, min(nu2, 1e6), f_stat))))
        return out


def _effect(frame: FrameModel, pose: RigidTransform, delta: np.ndarray) -> tuple[float, float]:
    """RMS displacement (mm) of the posed tube end points and rotation (deg) of a small
    pose change ``delta`` (rotation vector about the LPS axes through the LPS origin, rad,
    then a shift, mm: the parameters of :mod:`zframe.uncertainty`)."""
    pts = pose.apply(np.vstack([frame.starts, frame.ends]))
    disp = _cross(delta[:3], pts) + delta[3:]
    return float(np.sqrt(np.mean(np.sum(disp**2, axis=1)))), float(np.degrees(np.linalg.norm(delta[:3])))


def pose_difference(frame: FrameModel, a: RigidTransform, b: RigidTransform) -> tuple[float, float]:
    """How far apart two poses of a frame are: RMS distance (mm) between the tube end
    points as each pose places them (LPS), and the rotation between them (degrees)."""
    pts = np.vstack([frame.starts, frame.ends])
    d = a.apply(pts) - b.apply(pts)
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1)))), rotation_angle_deg(a.rotation.T @ b.rotation)


def detect_motion(frame: FrameModel, obs: Observations, pose: RigidTransform,
                params: ConsistencyParams = ConsistencyParams()) -> MotionTest:
    """Test whether the slices before and after some point want different poses.

    Parameters
    ----------
    frame : FrameModel
    obs : Observations
        The centres the pose was fitted to (inliers only).
    pose : RigidTransform
        The common fit (frame -> LPS).
    params : ConsistencyParams

    Returns
    -------
    MotionTest
    """
    slices = sorted({int(k) for k in obs.slice_index},
                    key=lambda k: float(obs.plane_point_lps[obs.slice_index == k][0] @ obs.normal[0]))
    none = MotionTest(False, None, tuple(slices), (), 0.0, 1.0, params.alpha, 0.0, 0.0)
    if len(slices) < 2 or len(obs) < params.min_centres:
        return none
    w = whitening(pose, frame, obs)
    res, jac = ResidualModel(frame, obs).with_jacobian(pose.rotation, pose.translation, pose.translation)
    r = np.einsum("nij,nj->ni", w, res).ravel()
    # d(measured - predicted) = -J dx; the sign does not matter for projections.
    j = np.einsum("nij,njk->nik", w, jac).reshape(-1, 6)
    # Each residual row's slice, as its place in ``slices`` (the first group of split i:
    # places 0..i).
    place = np.full(int(obs.slice_index.max()) + 1, -1)
    place[slices] = np.arange(len(slices))
    rows_place = np.repeat(place[obs.slice_index], 2)
    rss0 = float(r @ r)
    n = r.size
    n_splits = len(slices) - 1
    null = _ErrorModel.of(frame, obs, w, r, j) if params.error_model else None
    coherent = (_coherent_test(obs, w, r, j, place[obs.slice_index], len(slices), null, params)
                if params.slice_shift else None)
    threshold = params.alpha / (n_splits + (coherent is not None))
    if coherent is not None and coherent[1] < threshold and params.shift_each_slice_out:
        coherent = _without_any_slice(frame, obs, w, r, j, place[obs.slice_index], len(slices), coherent, params)
    tested = []  # (split, gain, da, db, f_stat, p) of the splits whose groups determine a pose each
    bases = []
    for i in range(n_splits):
        a = rows_place <= i
        gain_a, pa, da, ua = _projection_gain(j[a], r[a], basis=True)
        gain_b, pb, db, ub = _projection_gain(j[~a], r[~a], basis=True)
        q = pa + pb - 6
        dof = n - pa - pb
        if pa < 6 or pb < 6 or dof <= 0:
            continue  # a group that does not determine a pose of its own cannot show a move
        if null is not None:
            tested.append([i, gain_a + gain_b, da, db])
            bases.append(null.split_basis(a, ua, ub))
        else:
            rss_split = max(rss0 - gain_a - gain_b, 1e-30)
            f_stat = ((gain_a + gain_b) / q) / (rss_split / dof)
            tested.append([i, gain_a + gain_b, da, db, f_stat, float(fdtrc(q, dof, f_stat))])
    if null is not None and tested:
        # Every split's null at once (each group's basis has 6 columns: same shapes).
        for row, (f_stat, p) in zip(tested, null.test_many([t[1] for t in tested], np.stack(bases))):
            row += [f_stat, p]
    best = None
    for i, _gain, da, db, f_stat, p in tested:
        if best is None or p < best[1]:
            best = (i, p, f_stat, da, db)
    if best is None:
        return _drift_or(none, coherent, slices, threshold, params)
    i, p, f_stat, da, db = best
    effect_mm, effect_deg = _effect(frame, pose, db - da)
    a = rows_place <= i
    # The jackknife costs a refit per centre: only worth it for a significant split.
    se_mm = _jackknife_se(frame, pose, j, r, a, obs) if p < threshold else float("nan")
    # How far the larger group's own pose is from the common one: the harm the other
    # group does to the reported pose, whatever it is made of.
    major_mm, major_deg = _effect(frame, pose, db if (~a).sum() >= a.sum() else da)
    big = effect_mm >= params.min_effect_mm or effect_deg >= params.min_effect_deg
    robust_move = big and effect_mm >= params.min_effect_se * se_mm
    harmful = major_mm >= params.min_effect_mm or major_deg >= params.min_effect_deg
    if p < threshold and harmful and not robust_move and params.harm_confidence is not None:
        # The pull harms the reported pose only beyond what its own uncertainty says.
        harmful = outside_confidence(frame, obs, pose, db if (~a).sum() >= a.sum() else da, params.harm_confidence)
    moved = p < threshold and (robust_move or harmful)
    step = MotionTest(bool(moved), slices[i], tuple(slices[: i + 1]), tuple(slices[i + 1:]), float(f_stat), p,
                      threshold, effect_mm, effect_deg, se_mm, major_mm, major_deg)
    return step if moved else _drift_or(step, coherent, slices, threshold, params)


def _drift_or(step: MotionTest, coherent, slices: list, threshold: float, params: ConsistencyParams) -> MotionTest:
    """The step test's result, or a drift when the slices' centres move together
    (:func:`_coherent_test`) significantly at ``threshold`` and by ``min_effect_mm``
    (the groups named are the step test's strongest split, or the slab's halves)."""
    if coherent is None:
        return step
    f_stat, p, displacements = coherent
    if not p < threshold:
        return step
    disp = displacements()
    if not np.nanmax(disp) >= params.min_effect_mm:
        return step
    if step.split_after is None:
        half = max(len(slices) // 2, 1)
        step = dataclasses.replace(step, split_after=slices[half - 1], first_group=tuple(slices[:half]),
                                   second_group=tuple(slices[half:]))
    shifts = tuple((k, float(d)) for k, d in zip(slices, disp) if np.isfinite(d))
    return dataclasses.replace(step, moved=True, kind="drift", f_statistic=f_stat, p_value=p, threshold_p=threshold,
                               effect_mm=float(np.nanmax(disp)), effect_deg=0.0, slice_shift_mm=shifts,
                               displaced=tuple(k for k, d in shifts if d >= params.min_effect_mm))


def _slice_shift_basis(obs: Observations, w: np.ndarray, place: np.ndarray, n_places: int,
                       min_centres: int) -> tuple[np.ndarray, list]:
    """Whitened columns ``(2N, 3G)`` of a rigid in-plane displacement of each slice's
    centres **all together** (a shift along the slice's u and v axes, mm, and a turn
    about its normal through the centres' mean, rad), for the slices (places in slice
    order) holding at least ``min_centres`` centres, and those places. Unwhitened, a
    column moves every centre of its slice alike: what a frame that moves between
    slices does to them, and what an error of one tube (a fill, a section's shape) does
    not."""
    n = len(obs)
    rel = obs.centre_lps - obs.plane_point_lps
    u = np.einsum("ni,ni->n", rel, obs.u_dir)
    v = np.einsum("ni,ni->n", rel, obs.v_dir)
    counts = np.bincount(place, minlength=n_places)
    used = [g for g in range(n_places) if counts[g] >= min_centres]
    if not used:
        return np.zeros((2 * n, 0)), used
    # The turn about each slice's centres' mean: the means slice by slice, the rest row by
    # row for every slice at once (the same operations on each row).
    mean_u, mean_v = np.zeros(n_places), np.zeros(n_places)
    for g in used:
        m = np.flatnonzero(place == g)
        mean_u[g], mean_v[g] = u[m].mean(), v[m].mean()
    col_of = np.full(n_places, -1)
    col_of[used] = np.arange(len(used))
    rows = np.flatnonzero(col_of[place] >= 0)
    at = place[rows]
    turn = np.stack([-(v[rows] - mean_v[at]), u[rows] - mean_u[at]], axis=1)
    cols = np.zeros((n, 2, len(used), 3))  # row (centre, axis), column (slice, move)
    gi = col_of[at]
    wr = w[rows]
    cols[rows, :, gi, 0] = np.einsum("nij,...nj->ni", wr, np.array([1.0, 0.0])[None, :])
    cols[rows, :, gi, 1] = np.einsum("nij,...nj->ni", wr, np.array([0.0, 1.0])[None, :])
    cols[rows, :, gi, 2] = np.einsum("nij,...nj->ni", wr, turn)
    return cols.reshape(2 * n, 3 * len(used)), used


def _without_any_slice(frame: FrameModel, obs: Observations, w: np.ndarray, r: np.ndarray, j: np.ndarray,
                       place: np.ndarray, n_places: int, found: tuple, params: ConsistencyParams) -> tuple:
    """``found`` (:func:`_coherent_test`'s result on all slices) with its p replaced by
    the largest p of the same test with any one slice left out (1 when some slice is
    indispensable): a frame that moves while the series is acquired displaces many
    slices, while the sections of one slice can share an error of their own (a tube end
    or an air pocket biasing them alike, which the pose's slice jackknife covers)."""
    f_stat, p, displacements = found
    disp = displacements()
    worst = p
    for g in range(n_places):
        keep = place != g
        if keep.all() or np.isnan(disp[g]):
            continue
        rows = np.repeat(keep, 2)
        sub = obs.select(keep)
        null = _ErrorModel.of(frame, sub, w[keep], r[rows], j[rows]) if params.error_model else None
        again = _coherent_test(sub, w[keep], r[rows], j[rows], place[keep], n_places, null, params)
        worst = max(worst, 1.0 if again is None else again[1])
    return f_stat, worst, lambda: disp


def _coherent_test(obs: Observations, w: np.ndarray, r: np.ndarray, j: np.ndarray, place: np.ndarray,
                   n_places: int, null, params: ConsistencyParams):
    """Do the slices' centres move together, slice by slice, beyond the common pose?

    The alternative gives every slice (with ``params.shift_min_centres`` centres or
    more) its own in-plane shift and turn of all its centres alike
    (:func:`_slice_shift_basis`), whatever their pattern along the slab or in time: a
    step, a ramp, a ramp that wraps round between two passes of a slab. Its gain over
    the common pose is tested against ``null`` (:class:`_ErrorModel`, scales from the
    residuals left by the alternative), or the classical F test when None. Returns
    ``(F, p, displacement)`` (``displacement()``: per place in slice order, the RMS
    displacement of that slice's centres, mm, NaN where not tested) or None when the
    alternative adds nothing testable."""
    s_cols, used = _slice_shift_basis(obs, w, place, n_places, params.shift_min_centres)
    if len(used) < 2:
        return None
    full = np.hstack([j, s_cols])
    uu, sv, _ = np.linalg.svd(full, full_matrices=False)
    keep = sv > sv.max() * 1e-8
    uu = uu[:, keep]
    rank = int(keep.sum())
    q = rank - 6
    dof = r.size - rank
    if q < 1 or dof < 1:
        return None
    proj = uu.T @ r
    q0 = null.q if null is not None else np.linalg.qr(j)[0]  # (the same QR of j)
    gain = max(float(proj @ proj) - float(np.sum((q0.T @ r) ** 2)), 0.0)
    if null is not None:
        f_stat, p = null.test(gain, uu)
    else:
        rss_alt = max(float(r @ r) - float(proj @ proj), 1e-30)
        f_stat = (gain / q) / (rss_alt / dof)
        p = float(fdtrc(q, dof, f_stat))
    # Each slice's displacement: worked out when asked for (only a significant drift is).
    return float(f_stat), float(p), partial(_slice_displacements, obs, s_cols, used, r - q0 @ (q0.T @ r), place,
                                            n_places)


def _slice_displacements(obs: Observations, s_cols: np.ndarray, used: list, left: np.ndarray, place: np.ndarray,
                         n_places: int) -> np.ndarray:
    """Each slice's displacement beyond the common pose (:func:`_coherent_test`): the
    shifts and turns (columns ``s_cols`` of places ``used``) that best explain what the
    common pose leaves (``left``), as per place in slice order the RMS displacement of
    that slice's centres, mm, NaN where not tested."""
    coef = np.linalg.lstsq(s_cols, left, rcond=None)[0].reshape(-1, 3)
    rel = obs.centre_lps - obs.plane_point_lps
    uv = np.stack([np.einsum("ni,ni->n", rel, obs.u_dir), np.einsum("ni,ni->n", rel, obs.v_dir)], axis=1)
    disp = np.full(n_places, np.nan)
    for g, (du, dv, dt) in zip(used, coef):
        m = place == g
        c = uv[m] - uv[m].mean(0)
        d = np.array([du, dv]) + dt * np.stack([-c[:, 1], c[:, 0]], axis=1)
        disp[g] = float(np.sqrt(np.mean(np.sum(d**2, axis=1))))
    return disp


def outside_confidence(frame: FrameModel, obs: Observations, pose: RigidTransform, delta: np.ndarray,
                       confidence: float) -> bool:
    """Is the pose change ``delta`` (the larger group's own pose from the common one,
    :mod:`zframe.uncertainty`'s parameters) outside the common pose's ``confidence``
    region, as :func:`zframe.uncertainty.pose_uncertainty` measures it on these centres
    (Mahalanobis distance against the chi-square quantile of 6 degrees)? True when
    that covariance cannot be had."""
    from .scipy_ufuncs import chdtri  # scipy.stats.chi2.isf

    from .uncertainty import pose_uncertainty

    try:
        cov = pose_uncertainty(frame, obs, pose).covariance
    except ValueError:
        return True
    try:
        d2 = float(delta @ np.linalg.solve(cov, delta))
    except np.linalg.LinAlgError:
        return True
    return d2 > float(chdtri(6, 1.0 - confidence))


def _jackknife_se(frame, pose, j, r, in_a, obs) -> float:
    """Delete-one-centre jackknife standard error (mm) of the groups' pose difference.

    A move shifts every centre after it the same way, so leaving any one out changes
    the difference little; a difference made by one or two biased centres (a cut or
    bitten section) collapses when they are left out."""
    centre_of_row = np.repeat(np.arange(len(obs)), 2)
    reps = []
    for c in range(len(obs)):
        keep = centre_of_row != c
        _, pa, da = _projection_gain(j[in_a & keep], r[in_a & keep])
        _, pb, db = _projection_gain(j[~in_a & keep], r[~in_a & keep])
        if pa < 6 or pb < 6:
            return float("inf")  # some centre is indispensable: the groups are too weakly determined
        reps.append(db - da)
    reps = np.array(reps)
    n = len(reps)
    mean = reps.mean(0)
    # Displacements of the tube ends under each replicate's deviation from the mean.
    pts = pose.apply(np.vstack([frame.starts, frame.ends]))
    dev = [_cross(d[:3], pts) + d[3:] for d in reps - mean]
    var = (n - 1) / n * np.sum([np.mean(np.sum(v**2, axis=1)) for v in dev])
    return float(np.sqrt(var))


def keep_larger_group(estimator: Estimator, obs: Observations, fit: RobustFit, motion: MotionTest,
                      params: ConsistencyParams = ConsistencyParams()) -> tuple[RobustFit, MotionTest, str | None]:
    """When two groups of slices want different poses and one holds at least
    ``params.keep_larger_fraction`` of the centres, that group's own pose (if it is
    itself consistent), the other left out, and a note saying so; else ``fit`` and
    ``motion`` unchanged and no note. Poses frame -> LPS."""
    frac = params.keep_larger_fraction
    if frac is None or motion.kind == "drift":
        # A drift (slices displaced together in no two-group pattern) has no still
        # group to keep: the frame moved while the series was acquired.
        return fit, motion, None
    in_first = np.isin(obs.slice_index, motion.first_group) & fit.inliers
    in_second = np.isin(obs.slice_index, motion.second_group) & fit.inliers
    major, minor = (in_first, motion.second_group) if in_first.sum() >= in_second.sum() else \
        (in_second, motion.first_group)
    if major.sum() < frac * (in_first.sum() + in_second.sum()):
        return fit, motion, None
    new = estimator(obs.select(major), fit.pose)
    if not new:
        return fit, motion, None
    inliers = np.zeros(len(obs), bool)
    inliers[major] = new.inliers
    again = detect_motion(estimator.frame, obs.select(inliers), new.pose, params)
    if again.moved:
        return fit, motion, None
    keep = sorted({int(k) for k in obs.slice_index[inliers]})
    note = (f"slices {slice_ranges(list(minor))} and {slice_ranges(keep)} want different poses "
            f"({motion.effect_mm:.2f} mm / {motion.effect_deg:.2f} deg apart: the frame moved, or those sections are "
            f"biased); slices {slice_ranges(list(minor))} were left out and the pose is that of slices "
            f"{slice_ranges(keep)}")
    return dataclasses.replace(new, inliers=inliers), again, note


def rejected_group_note(estimator: Estimator, obs: Observations, fit: RobustFit, rejected, kept,
                        params: ConsistencyParams = ConsistencyParams()) -> str:
    """How far the slices whose centres were all rejected are from the others' pose: a
    group of slices that wants its own pose means the frame moved between them."""
    text = f"slice(s) {slice_ranges(rejected)} disagree with slice(s) {slice_ranges(kept)} (all their centres rejected)"
    sub = obs.select(np.isin(obs.slice_index, rejected))
    own = estimator(sub, fit.pose) if len(sub) >= params.group_min_centres else None
    if own and np.count_nonzero(own.inliers) >= params.group_min_share * len(sub):
        mm, deg = pose_difference(estimator.frame, own.pose, fit.pose)
        text += f": alone they give a pose {mm:.2f} mm / {deg:.2f} deg away"
        if max(rejected) < min(kept) or min(rejected) > max(kept):
            a, b = (max(rejected), min(kept)) if max(rejected) < min(kept) else (max(kept), min(rejected))
            text += f", as if the frame moved between slices {a} and {b}"
    return text
