"""``zframe.localize``: volume -> frame pose, with quality figures or a clear failure.

This module only orchestrates the stages (detection -> matching -> solving) and judges
the result; each stage lives in its own module. The returned pose maps **frame**
coordinates to DICOM patient **LPS** (mm); ``frame_to_ras`` is the same pose with the
target expressed in RAS (3D Slicer's convention).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from .detection import SliceDetections, detect_slice
from .geometry import FrameModel, load_frame
from .matching import SliceMatch, match_slice
from .solving import (
    SOLVE_METHODS,
    Observations,
    SolveError,
    in_plane_residuals_mm,
    solve,
)
from .transform import RigidTransform
from .volume import Volume

__all__ = ["Z_TOWARD", "Fiducial", "Localization", "SliceStatus", "localize"]

log = logging.getLogger(__name__)

#: Patient directions accepted by ``z_toward`` (unit vectors in LPS).
Z_TOWARD = {
    "L": np.array([1.0, 0, 0]), "R": np.array([-1.0, 0, 0]),
    "P": np.array([0, 1.0, 0]), "A": np.array([0, -1.0, 0]),
    "S": np.array([0, 0, 1.0]), "I": np.array([0, 0, -1.0]),
}

#: The frame's z axis must be at least this far from perpendicular to the hint (deg).
_HINT_MIN_DEG = 30.0


@dataclass(frozen=True)
class Fiducial:
    """One tube centre used (or rejected) by the fit.

    ``lps`` is the measured centre (mm, LPS); ``predicted_lps`` where the posed tube
    crosses the slice's centre plane; ``residual_mm`` their in-plane distance;
    ``centre_rc`` the centre in pixels (row, column) of its slice; ``flipped`` whether
    the flipping method repaired the blob (a damaged section).
    """

    slice: int
    tube: str
    lps: np.ndarray
    predicted_lps: np.ndarray
    residual_mm: float
    centre_rc: np.ndarray
    inlier: bool = True
    flipped: bool = False


@dataclass(frozen=True)
class SliceStatus:
    """What happened to one slice: ``status`` is "used", "skipped" or "rejected"."""

    index: int
    status: str
    n_candidates: int
    n_matched: int
    reason: str = ""


@dataclass(frozen=True)
class Localization:
    """Result of :func:`localize`. ``pose`` is frame -> LPS (mm); ``None`` on failure.

    ``ok`` is true only when a pose was found **and** passed its own quality checks.
    """

    ok: bool
    pose: RigidTransform | None
    frame: str
    method: str
    centre_method: str
    slices_used: list[int]
    fiducials: list[Fiducial]
    residual_rms_mm: float | None
    residual_max_mm: float | None
    warnings: list[str]
    error: str | None
    slice_status: list[SliceStatus] = field(default_factory=list)
    detections: dict = field(default_factory=dict)  # slice -> SliceDetections
    matches: dict = field(default_factory=dict)  # slice -> SliceMatch
    timings_s: dict = field(default_factory=dict)
    # --- issue 11 (zframe.uncertainty): the pose's error bar, None on failure ---
    uncertainty: object = None  # PoseUncertainty: covariance, SDs, TRE at the target

    @property
    def frame_to_lps(self) -> RigidTransform | None:
        return self.pose

    @property
    def frame_to_ras(self) -> RigidTransform | None:
        """The pose with its target in RAS (x, y negated): frame -> RAS, mm."""
        return None if self.pose is None else self.pose.target_lps_to_ras()


def _slice_range(spec, n: int) -> list[int]:
    if spec is None:
        return list(range(n))
    if isinstance(spec, str):
        try:
            a, b = spec.split(":")
            start = int(a) if a.strip() else 0
            end = int(b) if b.strip() else n
        except ValueError:
            raise ValueError(f"slices must look like START:END (0-based, END exclusive), got {spec!r}") from None
    elif isinstance(spec, slice):
        start, end = spec.start or 0, n if spec.stop is None else spec.stop
    else:
        idx = sorted(int(i) for i in spec)
        bad = [i for i in idx if not 0 <= i < n]
        if bad:
            raise ValueError(f"slice indices {bad} are outside 0..{n - 1}")
        return idx
    if not (0 <= start < end <= n):
        raise ValueError(f"slice range {start}:{end} is outside the volume's 0:{n} (0-based, END exclusive)")
    return list(range(start, end))


def _hint_vector(z_toward) -> np.ndarray:
    if isinstance(z_toward, str):
        key = z_toward.strip().upper()
        if key not in Z_TOWARD:
            raise ValueError(f"z_toward must be one of {', '.join(Z_TOWARD)} (patient directions), got {z_toward!r}")
        return Z_TOWARD[key]
    v = np.asarray(z_toward, float)
    if v.shape != (3,) or not np.isfinite(v).all() or np.linalg.norm(v) == 0:
        raise ValueError("z_toward must be a patient direction letter or a nonzero LPS 3-vector")
    return v / np.linalg.norm(v)


def localize(
    volume: Volume,
    frame: str | FrameModel = "z001",
    method: str = "multi-slice",
    centre_method: str = "flip",
    slices=None,
    z_toward="S",
    max_rms_mm: float | None = None,
) -> Localization:
    """Find the frame's pose (frame -> LPS, mm) in a volume.

    Parameters
    ----------
    volume : Volume
        Parallel slices cutting the frame's tubes (see :func:`zframe.io.load`).
    frame : str or FrameModel
        Frame model name (``"z001"``), JSON path, or model.
    method : {"multi-slice", "line-fit", "single-image"}
        Pose solver (see :mod:`zframe.solving`).
    centre_method : {"flip", "centroid"}
        Blob centre method (see :mod:`zframe.detection`).
    slices : "START:END", slice, list of int, optional
        Slices to use (0-based along the volume's slice axis, END exclusive). Default:
        automatic, every slice where the frame is seen well enough.
    z_toward : str or (3,) array
        Patient direction (``L R A P S I``, or an LPS vector) that frame +z points
        toward; resolves the frame's 180 degree twin. The fit fails, asking for another
        hint, when the frame's z axis is within 30 degrees of perpendicular to it.
    max_rms_mm : float, optional
        In-plane residual RMS above which the pose is reported as failed. Default:
        the larger of 0.75 mm and one pixel.

    Returns
    -------
    Localization
        Never raises for a frame that is not found; check ``.ok`` and ``.error``.
        Raises ``ValueError`` for invalid arguments.
    """
    t_start = time.perf_counter()
    timings = {"detect": 0.0, "match": 0.0, "solve": 0.0}
    frame_model = load_frame(frame)
    if method not in SOLVE_METHODS:
        raise ValueError(f"method must be one of {', '.join(SOLVE_METHODS)}, got {method!r}")
    hint = _hint_vector(z_toward)
    wanted = _slice_range(slices, volume.n_slices)
    auto = slices is None
    if max_rms_mm is None:
        max_rms_mm = max(0.75, *volume.pixel_spacing_mm)
    warnings = list(volume.warnings)
    scan = _scan_slices(volume, frame_model, wanted, centre_method, auto, timings)
    used = _choose_slices(scan, frame_model, wanted, auto, warnings)

    def fail(error: str, pose=None, fiducials=None, rms=None, rmax=None) -> Localization:
        timings["total"] = time.perf_counter() - t_start
        return Localization(
            False, pose, frame_model.name, method, centre_method, used, fiducials or [], rms, rmax,
            warnings, error, [scan.status[k] for k in wanted], scan.detections, scan.matches, timings,
        )

    if not used:
        return fail(_not_found_message(scan, frame_model, len(wanted)))
    major = _align_orientations(scan, frame_model, used, volume.pixel_spacing_mm, warnings)
    if not used:
        return fail("no frame found: the slices disagree on the frame's orientation")

    obs, rc_of = _observations(volume, frame_model, used, scan.detections, scan.matches)
    method_eff = method
    if len(used) == 1 and method != "single-image":
        warnings.append(f"only one slice ({used[0]}) shows the frame: using the single-image method")
        method_eff = "single-image"
    t0 = time.perf_counter()
    try:
        result = solve(frame_model, obs, method_eff, orientation=major)
    except SolveError as exc:
        return fail(f"cannot solve the pose with {method_eff}: {exc}")
    except (np.linalg.LinAlgError, ValueError) as exc:
        return fail(f"pose fit failed numerically ({exc}); the detections do not determine a pose")
    timings["solve"] = time.perf_counter() - t0
    warnings.extend(result.notes)

    pose, perm, err = _resolve_twin(result.pose, frame_model, hint, z_toward)
    # Second pass: label every slice's candidates by where the pose puts the tubes
    # (mends slices the pattern matcher mislabelled, e.g. partial views), then refit.
    # The labels come from the robust multi-slice pose whatever the method: a method
    # without outlier handling may have been thrown by the very labels being mended.
    t0 = time.perf_counter()
    guide, guide_err = pose, err
    if method_eff != "multi-slice":
        try:
            g = solve(frame_model, obs, "multi-slice", orientation=major)
            guide, _, guide_err = _resolve_twin(g.pose, frame_model, hint, z_toward)
        except (SolveError, np.linalg.LinAlgError, ValueError):
            pass
    if guide_err:
        return fail(guide_err)
    if err is None:
        obs = obs.with_tubes(np.array(perm)[obs.tube])
    guided = _guided_observations(volume, frame_model, scan, wanted, guide)
    if guided is not None and (err is not None or _labels(guided[0]) != _labels(obs)):
        orientation = 1 if float(guide.rotation[:, 2] @ volume.normal) >= 0 else -1
        try:
            result2 = solve(frame_model, guided[0], method_eff, orientation=orientation)
        except (SolveError, np.linalg.LinAlgError, ValueError):
            result2 = None
        if result2 is not None:
            pose2, perm2, err2 = _resolve_twin(result2.pose, frame_model, hint, z_toward)
            if err2 is None and perm2 == list(range(len(frame_model.tubes))):
                obs, rc_of, result, pose, err = guided[0], guided[1], result2, pose2, None
                for k in {int(i) for i in obs.slice_index} - set(used):
                    st = scan.status[k]
                    scan.status[k] = SliceStatus(k, "used", st.n_candidates, st.n_matched,
                                                 "tubes labelled by the fitted pose")
                used[:] = sorted({int(i) for i in obs.slice_index})
    if err:
        return fail(err)
    timings["solve"] += time.perf_counter() - t0
    fiducials = _fiducials(pose, frame_model, obs, rc_of, result.inliers)
    inl = result.inliers
    rnorm = np.array([f.residual_mm for f in fiducials])
    rms = float(np.sqrt(np.mean(rnorm[inl] ** 2))) if inl.any() else float("inf")
    rmax = float(rnorm[inl].max()) if inl.any() else float("inf")
    slices_fit = sorted({int(k) for k in obs.slice_index[inl]})
    for k in used:
        if k not in slices_fit:
            st = scan.status[k]
            scan.status[k] = SliceStatus(k, "rejected", st.n_candidates, st.n_matched,
                                         "all its centres were rejected by the fit")
    used[:] = slices_fit
    if auto:
        log.info("automatic slice choice: %s", used)
    problems = _quality_problems(rms, rmax, int(inl.sum()), len(inl), max_rms_mm)
    if not problems and method_eff != "multi-slice":
        problems.extend(_compare_with_best_fit(pose, frame_model, obs.select(inl), rms, method_eff))
    if problems:
        return fail("pose failed its quality check: " + "; ".join(problems), pose, fiducials, rms, rmax)
    # --- issue 11: attach the pose's uncertainty (zframe.uncertainty.pose_uncertainty) ---
    from .uncertainty import pose_uncertainty

    try:
        uncertainty = pose_uncertainty(frame_model, obs, pose, inl)
    except ValueError:  # too few centres to measure the noise, or a singular fit
        uncertainty = None
    # --- end issue 11 ---
    timings["total"] = time.perf_counter() - t_start
    return Localization(
        True, pose, frame_model.name, method_eff, centre_method, used, fiducials, rms, rmax, warnings, None,
        [scan.status[k] for k in wanted], scan.detections, scan.matches, timings, uncertainty=uncertainty,
    )


@dataclass
class _Scan:
    """Per-slice detections, matches and statuses gathered by :func:`_scan_slices`."""

    detections: dict
    matches: dict
    status: dict
    strongest: tuple | None
    tolerance_mm: float


def _n_diagonals(frame: FrameModel, m: SliceMatch) -> int:
    return sum(m.assignment[i] is not None for i, t in enumerate(frame.tubes) if not t.is_parallel)


def _centres_mm(det: SliceDetections, spacing) -> np.ndarray:
    """Blob centres in the slice's in-plane mm coordinates ``(u, v)`` (row dir, col dir)."""
    sr, sc = spacing
    return np.array([[b.centre_rc[1] * sc, b.centre_rc[0] * sr] for b in det.blobs]).reshape(-1, 2)


def _scan_slices(volume: Volume, frame: FrameModel, wanted, centre_method, auto, timings) -> _Scan:
    """Detect and match every wanted slice; mark each used or skipped (with the reason)."""
    radius = float(np.median(frame.radii_mm))
    tol = max(3.0, radius)
    n_tubes = len(frame.tubes)
    min_auto = max(4, n_tubes - 2)
    scan = _Scan({}, {}, {}, None, tol)
    last_affine = None
    for k in wanted:
        t0 = time.perf_counter()
        det = detect_slice(volume.voxels[k], volume.pixel_spacing_mm, radius, centre_method)
        timings["detect"] += time.perf_counter() - t0
        scan.detections[k] = det
        for b in det.blobs:
            if scan.strongest is None or b.signal > scan.strongest[1].signal:
                scan.strongest = (k, b)
        if len(det.blobs) < 3:
            scan.status[k] = SliceStatus(k, "skipped", len(det.blobs), 0, f"{len(det.blobs)} candidate(s)")
            continue
        t0 = time.perf_counter()
        m = match_slice(_centres_mm(det, volume.pixel_spacing_mm), frame, tolerance_mm=tol,
                        hint_affine=last_affine)
        timings["match"] += time.perf_counter() - t0
        if m is None:
            scan.status[k] = SliceStatus(k, "skipped", len(det.blobs), 0, "no frame pattern among the candidates")
            continue
        scan.matches[k] = m
        if m.n_matched >= n_tubes - 1:
            last_affine = m.affine
        if auto and (m.n_matched < min_auto or _n_diagonals(frame, m) == 0):
            scan.status[k] = SliceStatus(k, "skipped", len(det.blobs), m.n_matched,
                                         f"only {m.n_matched} of {n_tubes} tubes matched")
            continue
        scan.status[k] = SliceStatus(k, "used", len(det.blobs), m.n_matched)
    return scan


def _choose_slices(scan: _Scan, frame: FrameModel, wanted, auto, warnings) -> list[int]:
    used = [k for k in wanted if scan.status[k].status == "used"]
    if not auto or len(used) >= 2:
        return used
    # Too few well-seen slices for a multi-slice fit: also take slices where at least
    # 4 tubes, one of them diagonal, were matched (partial views).
    relaxed = [k for k in wanted if scan.status[k].status == "skipped" and k in scan.matches
               and scan.matches[k].n_matched >= 4 and _n_diagonals(frame, scan.matches[k]) > 0]
    for k in relaxed:
        st = scan.status[k]
        scan.status[k] = SliceStatus(k, "used", st.n_candidates, st.n_matched, "partial view (relaxed slice choice)")
    if relaxed:
        warnings.append("few slices show the whole frame; also using partial views in slice(s) "
                        f"{', '.join(map(str, relaxed))}")
    return sorted(used + relaxed)


def _not_found_message(scan: _Scan, frame: FrameModel, n_searched: int) -> str:
    if scan.strongest is None:
        return f"no frame found: searched {n_searched} slice(s) and found no bright candidate blob"
    k, b = scan.strongest
    n_tubes = len(frame.tubes)
    return (
        f"no frame found: searched {n_searched} slice(s); the strongest candidate was in slice {k} at "
        f"row {b.centre_rc[0]:.1f}, column {b.centre_rc[1]:.1f} ({b.area_mm2:.0f} mm2), and no slice showed "
        f"the {frame.name} pattern ({max(4, n_tubes - 2)}+ of {n_tubes} tubes)"
    )


def _align_orientations(scan: _Scan, frame: FrameModel, used: list, spacing, warnings) -> int:
    """Make every used slice agree on the frame's orientation (majority); re-match or drop
    the odd ones out (``used`` is edited in place). Returns the orientation, +1 or -1."""
    votes = [scan.matches[k].orientation for k in used]
    major = 1 if votes.count(1) >= votes.count(-1) else -1
    for k in list(used):
        old = scan.matches[k]
        if old.orientation == major:
            continue
        det = scan.detections[k]
        m = match_slice(_centres_mm(det, spacing), frame, tolerance_mm=scan.tolerance_mm, prefer_orientation=major)
        if m is not None and m.orientation == major and m.n_matched >= old.n_matched:
            scan.matches[k] = m
            continue
        used.remove(k)
        scan.status[k] = SliceStatus(k, "rejected", len(det.blobs), old.n_matched,
                                     "pattern seen mirrored relative to the other slices")
        warnings.append(f"slice {k}: frame pattern inconsistent with the other slices; not used")
    return major


def _labels(obs: Observations) -> set:
    return {(int(k), int(t)) for k, t in zip(obs.slice_index, obs.tube)}


def _guided_observations(volume: Volume, frame: FrameModel, scan: _Scan, wanted, pose):
    """Label candidates by the pose's predicted tube crossings (nearest within the
    matching tolerance, each candidate used once). ``None`` when nothing is labelled."""
    from .solving import predict_crossings_lps

    sr, sc = volume.pixel_spacing_mm
    n_tubes = len(frame.tubes)
    radius = float(np.median(frame.radii_mm))
    keep = []
    for k in wanted:
        det = scan.detections.get(k)
        if det is None or not det.blobs:
            continue
        probe = Observations(np.full(n_tubes, k), np.arange(n_tubes), np.zeros((n_tubes, 3)),
                             np.repeat(volume.origins_lps[k][None], n_tubes, 0),
                             np.repeat(volume.row_dir[None], n_tubes, 0), np.repeat(volume.col_dir[None], n_tubes, 0))
        pred_rc = volume.lps_to_pixel(k, predict_crossings_lps(pose, frame, probe))
        cand_rc = np.array([b.centre_rc for b in det.blobs])
        d = np.hypot((pred_rc[:, None, 0] - cand_rc[None, :, 0]) * sr, (pred_rc[:, None, 1] - cand_rc[None, :, 1]) * sc)
        # Sections closer than two radii plus the blur rim run into each other (a
        # diagonal near the corner tube it meets): neither centroid is clean.
        gap = np.hypot((pred_rc[:, None, 0] - pred_rc[None, :, 0]) * sr, (pred_rc[:, None, 1] - pred_rc[None, :, 1]) * sc)
        np.fill_diagonal(gap, np.inf)
        crowded = gap.min(axis=1) < 2.0 * radius + 2.0
        d[crowded] = np.inf
        assignment: list = [None] * n_tubes
        taken: set[int] = set()
        for flat in np.argsort(d, axis=None):
            t, c = np.unravel_index(flat, d.shape)
            if d[t, c] > scan.tolerance_mm:
                break
            if assignment[t] is None and int(c) not in taken:
                assignment[t] = int(c)
                taken.add(int(c))
        if sum(a is not None for a in assignment) >= 3:
            keep.append((k, assignment))
    if not keep:
        return None
    matches = {k: SliceMatch(a, np.zeros((2, 3)), 1, 0.0) for k, a in keep}
    return _observations(volume, frame, [k for k, _ in keep], scan.detections, matches)


def _fiducials(pose, frame: FrameModel, obs: Observations, rc_of, inliers) -> list[Fiducial]:
    res = in_plane_residuals_mm(pose, frame, obs)
    rnorm = np.linalg.norm(res, axis=1)
    predicted = obs.centre_lps - (res[:, :1] * obs.u_dir + res[:, 1:] * obs.v_dir)
    return [
        Fiducial(int(obs.slice_index[i]), frame.tubes[int(obs.tube[i])].name, obs.centre_lps[i].copy(),
                 predicted[i], float(rnorm[i]), rc_of[i][0], bool(inliers[i]), rc_of[i][1])
        for i in range(len(obs))
    ]


def _compare_with_best_fit(pose, frame: FrameModel, obs: Observations, rms: float, method: str) -> list[str]:
    """A pose from a method without its own outlier handling (line-fit, single-image)
    must explain the centres nearly as well as the best fit of the same centres does:
    a weakly constrained view can let such a method settle on a pose that is wrong by
    millimetres yet leaves sub-millimetre residuals."""
    orientation = 1 if float(pose.rotation[:, 2] @ obs.normal[0]) >= 0 else -1
    try:
        best = solve(frame, obs, "multi-slice", orientation=orientation).pose
    except (SolveError, np.linalg.LinAlgError, ValueError):
        return []
    r_best = np.linalg.norm(in_plane_residuals_mm(best, frame, obs), axis=1)
    rms_best = float(np.sqrt(np.mean(r_best**2)))
    moved = float(np.linalg.norm(best.translation - pose.translation))
    if rms > 2.0 * rms_best + 0.05 and moved > 0.1:
        return [f"the {method} pose leaves an in-plane RMS of {rms:.2f} mm where the best fit of the same "
                f"centres leaves {rms_best:.2f} mm, {moved:.2f} mm away; use --method multi-slice"]
    return []


def _quality_problems(rms: float, rmax: float, n_inliers: int, n_total: int, max_rms_mm: float) -> list[str]:
    """Why a fitted pose must not be trusted (empty when it passes)."""
    problems = []
    if rms > max_rms_mm:
        problems.append(f"in-plane residual RMS {rms:.2f} mm exceeds {max_rms_mm:.2f} mm")
    if rmax > 3 * max_rms_mm:
        problems.append(f"largest residual {rmax:.2f} mm exceeds {3 * max_rms_mm:.2f} mm")
    if n_inliers < 6:
        problems.append(f"only {n_inliers} centres support the pose")
    elif n_inliers < 0.7 * n_total:
        problems.append(f"only {n_inliers} of {n_total} matched centres agree with the pose")
    return problems


def _observations(volume: Volume, frame: FrameModel, used, detections, matches):
    rows = []
    for k in used:
        det, m = detections[k], matches[k]
        for ti, ci in enumerate(m.assignment):
            if ci is None:
                continue
            blob = det.blobs[ci]
            rc = blob.centre_rc
            rows.append((k, ti, volume.pixel_to_lps(k, rc[0], rc[1]), rc, blob.centre_cov_rc, blob.damaged))
    n = len(rows)
    obs = Observations(
        np.array([r[0] for r in rows], int),
        np.array([r[1] for r in rows], int),
        np.array([r[2] for r in rows], float).reshape(n, 3),
        volume.origins_lps[[r[0] for r in rows]].reshape(n, 3),
        np.repeat(volume.row_dir[None], n, 0),
        np.repeat(volume.col_dir[None], n, 0),
        _covariances_uv([r[4] for r in rows], volume.pixel_spacing_mm),
    )
    return obs, [(np.asarray(r[3], float), bool(r[5])) for r in rows]


def _covariances_uv(covs_rc, spacing):
    """Pixel (row, col) covariances -> in-plane (u, v) mm^2 (u along columns, v along rows)."""
    if not covs_rc or any(c is None for c in covs_rc):
        return None
    sr, sc = spacing
    j = np.array([[0.0, sc], [sr, 0.0]])
    return np.einsum("ij,njk,lk->nil", j, np.array(covs_rc, float), j)


def _resolve_twin(pose: RigidTransform, frame: FrameModel, hint: np.ndarray, z_toward):
    """Pick among the poses the images cannot tell apart the one whose +z follows the hint."""
    sym = frame.symmetries()
    identity_perm = list(range(len(frame.tubes)))
    if len(sym) == 1:
        return pose, identity_perm, None
    best = None
    for s, perm in sym:
        cand = pose @ s.inverse()
        dot = float(cand.rotation[:, 2] @ hint)
        if best is None or dot > best[0]:
            best = (dot, cand, perm)
    dot, cand, perm = best
    angle = float(np.degrees(np.arccos(np.clip(dot, -1, 1))))
    if abs(90.0 - angle) < _HINT_MIN_DEG or dot < np.sin(np.radians(_HINT_MIN_DEG)):
        name = z_toward if isinstance(z_toward, str) else np.round(hint, 3).tolist()
        return None, identity_perm, (
            f"cannot tell the frame from its 180-degree twin: its z axis is {angle:.0f} deg from the hint "
            f"direction {name}; pass --z-toward (L, R, A, P, S or I) for the direction frame +z points to"
        )
    return cand, perm, None
