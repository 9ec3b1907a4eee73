"""Turn a :class:`~zframe.localization.Localization` into what people read and files
other programs load: a short text summary, the JSON result, the 4x4 matrix text.

Last stage of the pipeline; nothing here changes a result.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np

from .localization import Localization
from .slices import slice_ranges

__all__ = ["EULER_CONVENTION", "SectionAccount", "euler_lines", "matrix_text", "hypothesis_rows", "outlier_text",
           "pose_text", "rotation_angles_deg", "section_accounts", "section_totals", "stage_lines", "warning_texts",
           "result_dict", "result_json", "slice_ranges", "summary_text", "uncertainty_lines"]


# ------------------------------------------------------------- every section found


@dataclasses.dataclass(frozen=True)
class SectionAccount:
    """Where every candidate blob (tube section) of one slice went.

    ``found`` = ``used + outliers + len(left_out) + unlabelled``: each candidate the
    detector kept is counted once. ``left_out`` names the tube a candidate sits on and
    why the pose's labelling refused it (``"off-shape: ..."``, ``"cut by the tube's end"``,
    ...); ``unlabelled`` candidates lie where no tube crosses; ``dropped`` are the spots
    the detector itself refused (not candidates), with its reasons.
    """

    slice: int
    found: int
    used: int
    outliers: int
    left_out: tuple  # ((tube, why), ...)
    unlabelled: int
    dropped: int = 0
    dropped_reasons: tuple = ()
    left_out_candidates: tuple = ()  # candidate index of each left_out entry
    unlabelled_candidates: tuple = ()

    @property
    def off_shape(self) -> int:
        return sum(why.startswith("off-shape") for _, why in self.left_out)

    def describe(self) -> str:
        """One sentence whose counts add up to ``found``."""
        parts = [f"{self.used} in the fit"]
        if self.outliers:
            parts.append(f"{self.outliers} left out by the fit as outlier(s)")
        if self.left_out:
            text = f"{len(self.left_out)} left out before the fit (" + "; ".join(f"{t} {w}" for t, w in self.left_out)
            if self.off_shape:
                text += f"; off-shape: {OFF_SHAPE_MEANING}"
            parts.append(text + ")")
        if self.unlabelled:
            parts.append(f"{self.unlabelled} where no tube crosses (not labelled)")
        text = f"{self.found} candidate(s): " + ", ".join(parts)
        if self.dropped:
            text += f"; besides, the detector refused {self.dropped} spot(s) ({self.dropped_summary()})"
        return text

    def dropped_summary(self) -> str:
        """The detector's reasons, grouped by their first words: ``"5 faint, 1 too small"``."""
        kinds: dict[str, int] = {}
        for why in self.dropped_reasons:
            kinds[why.split(" (")[0]] = kinds.get(why.split(" (")[0], 0) + 1
        return ", ".join(f"{n} {k}" for k, n in sorted(kinds.items(), key=lambda kv: -kv[1]))


def section_accounts(loc: Localization) -> list[SectionAccount]:
    """One :class:`SectionAccount` per slice searched: every candidate the detector kept,
    counted once as used, outlier, left out before the fit (with the tube and why) or not
    labelled. Read from the stages; nothing is recomputed but the look-up that names the
    tube of a refused section: the free candidate nearest to where the pose puts that tube,
    if it lies within half the distance to the next tube's crossing (pixels; a blob nearer
    another tube, or out between them, is not that tube's section)."""
    from .matching import CrossingStatus

    st = loc.stages
    obs, fit = st.observations, st.fit
    frame = loc.frame_model
    names = frame.tube_names
    in_fit: dict[int, dict[int, bool]] = {}
    if obs is not None and fit is not None and obs.candidate is not None:
        for i in range(len(obs)):
            in_fit.setdefault(int(obs.slice_index[i]), {})[int(obs.candidate[i])] = bool(fit.inliers[i])
    why_status = {CrossingStatus.END: "cut by the tube's end", CrossingStatus.CROWDED: "runs into another tube's section",
                  CrossingStatus.OUTSIDE: "at the image edge (not whole)"}
    out = []
    for k in st.slices:
        det = st.detections.get(k)
        blobs = list(det.blobs) if det is not None else []
        fitted = in_fit.get(k, {})
        used = sum(fitted.values())
        outliers = len(fitted) - used
        free = [i for i in range(len(blobs)) if i not in fitted]
        left, left_idx = [], []
        lab = st.labels.get(k)
        if lab is not None and free:
            pred_all = np.asarray(lab.predicted_rc, float)
            for t, status in enumerate(lab.status):
                assigned = lab.assignment[t]
                if status == CrossingStatus.SEEN and assigned is not None and assigned in free:
                    why = "left out with its slice (it disagrees with the others)"
                    cand = assigned
                elif status == CrossingStatus.MISSHAPEN or status in why_status:
                    pred = pred_all[t]
                    if not np.isfinite(pred).all() or not free:
                        continue
                    others = np.delete(pred_all, t, axis=0)
                    others = others[np.isfinite(others).all(1)]
                    gap = float(np.min(np.linalg.norm(others - pred, axis=1))) if len(others) else np.inf
                    d = [float(np.linalg.norm(np.asarray(blobs[i].centre_rc, float) - pred)) for i in free]
                    j = int(np.argmin(d))
                    if not d[j] < 0.5 * gap:
                        continue
                    cand = free[j]
                    why = (_off_shape_why(blobs[cand], frame.radii_mm[t]) if status == CrossingStatus.MISSHAPEN
                           else why_status[status])
                else:
                    continue
                free.remove(cand)
                left.append((names[t] if t < len(names) else f"T{t + 1}", why))
                left_idx.append(cand)
        rejected = list(det.rejected) if det is not None else []
        reasons = tuple(str(w) for _, w in rejected)
        out.append(SectionAccount(k, len(blobs), used, outliers, tuple(left), len(free), len(rejected), reasons,
                                  tuple(left_idx), tuple(free)))
    return out


#: What "off-shape" means, said once where it is used.
OFF_SHAPE_MEANING = ("the blob's second moments are not those the pose predicts for the tube's section, so its "
                     "centre is off the axis (a section cut, split by a bubble or merged with another)")


def _off_shape_why(blob, radius_mm: float) -> str:
    axes = getattr(blob, "axes_mm", None)
    if axes is None or len(axes) != 2:
        return "off-shape"
    return f"off-shape (moment axes {float(max(axes)):.1f} x {float(min(axes)):.1f} mm, tube radius {float(radius_mm):.1f} mm)"


def section_totals(accounts) -> dict:
    """Counts over every slice (the summary line, the JSON ``sections`` and the QA report
    give these same numbers)."""
    acc = list(accounts)
    return {"found": sum(a.found for a in acc), "used": sum(a.used for a in acc),
            "outliers": sum(a.outliers for a in acc), "off_shape": sum(a.off_shape for a in acc),
            "left_out_other": sum(len(a.left_out) - a.off_shape for a in acc),
            "unlabelled": sum(a.unlabelled for a in acc), "detector_refused": sum(a.dropped for a in acc)}


def sections_sentence(totals: dict) -> str:
    """``"49 tube sections found: 41 in the fit, 8 off-shape, ..."`` (counts add up)."""
    parts = [f"{totals['used']} in the fit"]
    for key, label in (("outliers", "outlier(s) left out by the fit"), ("off_shape", "off-shape (left out)"),
                       ("left_out_other", "cut by a tube end or crowded (left out)"),
                       ("unlabelled", "where no tube crosses")):
        if totals[key]:
            parts.append(f"{totals[key]} {label}")
    return f"{totals['found']} candidate section(s) found: " + ", ".join(parts)


# ------------------------------------------------------------- stages (-v)


def stage_lines(loc: Localization) -> list[str]:
    """One line per pipeline stage: its wall time (``loc.timings_s``) and what it found."""
    st = loc.stages
    n_cand = sum(len(d.blobs) for d in st.detections.values())
    counts = {
        "detect": f"{n_cand} candidate blob(s) in {len(st.slices)} slice(s)",
        "match": f"the frame pattern in {len(st.matches)} slice(s), seeds {slice_ranges(st.seeds) or 'none'}",
        "solve": (f"{0 if st.observations is None else len(st.observations)} labelled centre(s), "
                  f"{0 if st.fit is None else int(np.count_nonzero(st.fit.inliers))} kept"),
        "hypotheses": ("none weighed" if st.hypotheses is None else
                       f"{len(st.hypotheses.hypotheses)} pose(s) weighed, "
                       f"{'decided by ' + st.hypotheses.decided_by if st.hypotheses.decided_by else 'undecided'}"),
        "consistency": ("not run" if st.motion is None else
                        ("motion" if st.motion.moved else "no motion") + f" (p = {st.motion.p_value:.2g})"
                        if st.motion.split_after is not None else "no split to test"),
        "uncertainty": ("not computed" if st.uncertainty is None else
                        f"TRE 95 % bound {getattr(st.uncertainty, 'tre_95_mm', float('nan')):.3f} mm"),
    }
    lines = []
    for name, seconds in st.timings_s.items():
        if name == "total":
            continue
        lines.append(f"{name}: {1000 * float(seconds):.1f} ms" + (f", {counts[name]}" if name in counts else ""))
    total = st.timings_s.get("total")
    verdict = "ok" if loc.ok else "failed"
    lines.append(f"localize: {verdict}" + (f" in {1000 * float(total):.1f} ms" if total is not None else "")
                 + f"; {sections_sentence(section_totals(section_accounts(loc)))}")
    return lines


def matrix_text(matrix: np.ndarray) -> str:
    """A 4x4 matrix as four lines of space-separated numbers (mm for the translation)."""
    m = np.asarray(matrix, float)
    return "\n".join(" ".join(f"{v: .9f}" for v in row) for row in m) + "\n"


#: How the summary, the QA report and the JSON give a rotation as three angles.
EULER_CONVENTION = ("extrinsic x-y-z (rotate about the fixed x axis, then y, then z: R = Rz Ry Rx), "
                    "degrees")


#: Below this ``cos(angle about y)`` the angles about x and z describe one turn (gimbal
#: lock): the angle about z is set to 0, as scipy's ``as_euler`` does (dimensionless;
#: 1e-7 is about 6e-6 deg from +-90 deg about y).
GIMBAL_COS = 1e-7


def rotation_angles_deg(rotation: np.ndarray) -> np.ndarray:
    """Angles (deg) about the fixed x, y, z axes of the space a rotation maps into, in the
    extrinsic x-y-z convention (``R = Rz @ Ry @ Rx``, scipy's ``"xyz"``).

    The closed form of ``Rotation.from_matrix(R).as_euler("xyz", degrees=True)`` (the
    same angles to about 1e-12 deg, and to 1e-7 deg within 1e-5 deg of gimbal lock,
    where only their sum or difference is defined; the same choice at gimbal lock: the
    angle about z is 0; tests/test_footprint.py checks it), written out so that the summary every
    ``zframe localize`` prints does not import scipy.spatial for three angles (its
    k-d trees, Delaunay and scipy.linalg come with it: about 0.1 s of CPU; issue 21).
    The about-y angle is in [-90, 90], the other two in (-180, 180].

    Examples
    --------
    >>> r = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 deg about z
    >>> rotation_angles_deg(r).round(6).tolist()
    [0.0, 0.0, 90.0]
    """
    m = np.asarray(rotation, float)
    cos_y = math.hypot(m[0, 0], m[1, 0])
    about_y = math.atan2(-m[2, 0], cos_y)
    if cos_y > GIMBAL_COS:
        about_x = math.atan2(m[2, 1], m[2, 2])
        about_z = math.atan2(m[1, 0], m[0, 0])
    elif about_y > 0:  # +90 deg about y: m[0, 1:] = sin, cos of (x - z)
        about_x, about_z = math.atan2(m[0, 1], m[0, 2]), 0.0
    else:  # -90 deg about y: m[0, 1:] = -sin, -cos of (x + z)
        about_x, about_z = math.atan2(-m[0, 1], -m[0, 2]), 0.0
    return np.degrees(np.array([about_x, about_y, about_z])) + 0.0  # + 0.0: no -0.0 in the summary


def euler_lines(loc: Localization) -> list[str]:
    """The pose's rotation as angles about the LPS axes (DICOM) and about the RAS axes
    (3D Slicer's view of the same pose), with the convention."""
    lps = rotation_angles_deg(loc.pose.rotation)
    ras = rotation_angles_deg(loc.frame_to_ras.rotation)
    return [
        "  rotation, " + EULER_CONVENTION + ":",
        f"    about LPS x, y, z (DICOM):        {lps[0]:+9.3f} {lps[1]:+9.3f} {lps[2]:+9.3f}",
        f"    about RAS x, y, z (3D Slicer):    {ras[0]:+9.3f} {ras[1]:+9.3f} {ras[2]:+9.3f}",
        f"    in all, frame axes {loc.pose.rotation_angle_deg:.3f} deg from the LPS axes, "
        f"{loc.frame_to_ras.rotation_angle_deg:.3f} deg from the RAS axes",
    ]


def pose_text(loc: Localization, source: str = "") -> str:
    """``--txt``: the 4x4 frame -> LPS matrix under ``#`` header lines saying what it maps
    (``numpy.loadtxt`` skips them and reads the matrix).

    Raises ``ValueError`` for a localization without an accepted pose.
    """
    if not loc.ok or loc.pose is None:
        raise ValueError("pose_text needs a successful localization (loc.ok)")
    from . import __version__

    head = [
        f"zframe {__version__} pose of frame model {loc.frame}" + (f", from {source}" if source else ""),
        "4x4 rigid transform frame -> LPS (DICOM patient coordinates), millimetres:",
        "p_lps = M @ [x, y, z, 1] for a point (x, y, z) in frame model coordinates;",
        "the last column is the frame origin in LPS. For 3D Slicer (RAS) negate the first two rows.",
        f"residual RMS {loc.residual_rms_mm:.3f} mm; slices used {slice_ranges(loc.slices_used)}",
    ]
    return "".join(f"# {line}\n" for line in head) + matrix_text(loc.pose.matrix)


def summary_text(loc: Localization, source: str = "", style: str = "python") -> str:
    """A few human lines: status, pose (LPS and RAS), residuals, slices, warnings.
    ``style``: how a failure names its fixes (``"python"`` parameters, ``"cli"`` flags)."""
    lines = []
    head = f"zframe: {source}" if source else "zframe"
    if loc.ok:
        n = len(loc.slices_used)
        how = (f"{loc.request.method} solver, {loc.request.centre_method} centres" if n > 1 else
               f"one slice: the {loc.request.method} solver on a single image, {loc.request.centre_method} centres")
        lines.append(f"{head}: frame {loc.frame} localized from {n} slice{'s' if n != 1 else ''} ({how})")
    else:
        lines.append(f"{head}: FAILED: {loc.verdict.describe(style)}")
    if loc.pose is not None:
        t = loc.pose.translation
        tr = loc.frame_to_ras.translation
        label = "pose" if loc.ok else "rejected pose (do not use)"
        lines.append(f"  {label}: frame origin at LPS ({t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}) mm"
                     f" = RAS ({tr[0]:.3f}, {tr[1]:.3f}, {tr[2]:.3f}) mm")
        lines.extend(euler_lines(loc))
        lines.append(f"  frame z axis in LPS {np.round(loc.pose.rotation[:, 2], 4).tolist()}")
        lines.append("  frame -> LPS matrix:")
        lines.extend("    " + row for row in matrix_text(loc.pose.matrix).splitlines())
    if loc.residual_rms_mm is not None:
        n_in = sum(f.inlier for f in loc.fiducials)
        lines.append(f"  in-plane residuals: RMS {loc.residual_rms_mm:.3f} mm, max {loc.residual_max_mm:.3f} mm, "
                     f"over the {n_in} centres in the fit")
    if loc.stages.detections:
        lines.append(f"  {sections_sentence(section_totals(section_accounts(loc)))}")
    lines.extend(uncertainty_lines(loc))
    lines.append(f"  slices used: {slice_ranges(loc.slices_used) or 'none'}")
    for w in warning_texts(loc):
        lines.append(f"  warning: {w}")
    return "\n".join(lines)


def uncertainty_lines(loc: Localization) -> list[str]:
    """Summary lines of the pose's error bar (``loc.uncertainty``; none when absent)."""
    u = getattr(loc, "uncertainty", None)
    if u is None or not loc.ok:
        return []
    t = ", ".join(f"{v:.3f}" for v in u.translation_sd_mm)
    r = ", ".join(f"{v:.3f}" for v in u.rotation_sd_deg)
    tgt = ", ".join(f"{v:g}" for v in u.target_frame_mm)
    return [
        f"  uncertainty (1 SD along / about LPS x, y, z): frame origin {t} mm; rotation {r} deg",
        f"  TRE at frame ({tgt}) mm: RMS {u.tre_rms_mm:.3f} mm, 95% bound {u.tre_95_mm:.3f} mm "
        "(first order, noise scales measured from the residuals)",
    ]


def result_dict(loc: Localization, source: str = "", style: str = "python") -> dict:
    """The JSON result (see the README's CLI contract). Matrices are nested lists.
    ``error`` names the fixes for ``style`` (``"python"`` parameters, ``"cli"`` flags);
    ``failure`` holds them as data (reason, detail, fixes)."""
    accounts = section_accounts(loc)
    failure = loc.verdict.failure
    return {
        "status": "ok" if loc.ok else "failed",
        "error": loc.verdict.describe(style),
        "failure": None if loc.ok or failure is None else failure.to_dict(),
        "input": source,
        "frame": loc.frame,
        "method": loc.request.method,
        "centre_method": loc.request.centre_method,
        "frame_to_lps": None if loc.pose is None or not loc.ok else loc.pose.matrix.tolist(),
        "frame_to_ras": None if loc.pose is None or not loc.ok else loc.frame_to_ras.matrix.tolist(),
        "rejected_frame_to_lps": loc.pose.matrix.tolist() if loc.pose is not None and not loc.ok else None,
        "rotation_deg": None if loc.pose is None or not loc.ok else {
            "convention": EULER_CONVENTION,
            "about_lps_xyz": [round(float(v), 6) for v in rotation_angles_deg(loc.pose.rotation)],
            "about_ras_xyz": [round(float(v), 6) for v in rotation_angles_deg(loc.frame_to_ras.rotation)]},
        "slices_used": list(loc.slices_used),
        "fiducials": [
            {
                "slice": f.slice,
                "tube": f.tube,
                "lps": [round(float(v), 6) for v in f.lps],
                "predicted_lps": [round(float(v), 6) for v in f.predicted_lps],
                "residual_mm": round(float(f.residual_mm), 6),
                "pixel_rc": [round(float(v), 4) for v in f.centre_rc],
                "inlier": f.inlier,
            }
            for f in loc.fiducials
        ],
        "residual_rms_mm": loc.residual_rms_mm,
        "residual_max_mm": loc.residual_max_mm,
        "slices": [
            {"slice": s.index, "status": s.status, "candidates": s.n_candidates, "matched": s.n_matched,
             "reason": slice_reason(s, a),
             "sections": {"found": a.found, "used": a.used, "outliers": a.outliers, "off_shape": a.off_shape,
                          "left_out": [{"tube": t, "why": w} for t, w in a.left_out], "unlabelled": a.unlabelled,
                          "detector_refused": a.dropped}}
            for s, a in zip(loc.slice_status, accounts)
        ],
        "sections": section_totals(accounts),
        "warnings": list(loc.warnings),
        "uncertainty": _uncertainty_dict(loc),
        "checks": [{"name": c.name, "passed": bool(c.passed), "value": _num(c.value), "limit": _num(c.limit)}
                   for c in loc.verdict.checks],
        "limits": None if loc.limits is None else {k: _num(v) if not isinstance(v, bool) else v
                                                   for k, v in dataclasses.asdict(loc.limits).items()},
        "hypotheses": _hypotheses_dict(loc),
        "motion": None if loc.motion is None else {
            "moved": bool(loc.motion.moved), "split_after": loc.motion.split_after,
            "p_value": _num(loc.motion.p_value), "threshold_p": _num(loc.motion.threshold_p),
            "effect_mm": _num(loc.motion.effect_mm), "effect_deg": _num(loc.motion.effect_deg)},
        "request": {k: list(v) if isinstance(v, tuple) else v for k, v in loc.request.items()},
        "params": loc.params.to_dict(),
    }


def slice_reason(status, account: SectionAccount) -> str:
    """What happened to a slice, never empty: the pipeline's own reason, or, for a used
    slice, what became of its candidates."""
    reason = status.reason
    if status.status == "used":
        detail = account.describe()
        return f"{reason}; {detail}" if reason else detail
    return reason or account.describe()


def _num(v):
    if v is None:
        return None
    v = float(v)
    return round(v, 6) if np.isfinite(v) else None


def hypothesis_rows(loc: Localization) -> list[dict]:
    """Every pose the frame's symmetries allowed, with its evidence and why it was kept or
    excluded (``[]`` when no hypotheses were weighed).

    Each row: ``symmetry`` (how it relates to the first fit), ``rotation_from_reported_deg``,
    ``explained_centres``, ``absent_crossings`` (tubes it predicts where the image is dark),
    ``penalty`` (unexplained centres + absent crossings), ``excluded_by_images``,
    ``outcome`` (``"reported"``, ``"excluded by the images"``, ``"excluded by a hint"``,
    ``"not excluded"``) and ``why`` (a sentence).
    """
    rep = loc.hypotheses
    if rep is None:
        return []
    ref_i = rep.chosen if rep.chosen is not None else (rep.undecided[0] if rep.undecided else rep.best)
    ref = rep.hypotheses[ref_i].pose
    best = rep.hypotheses[rep.best]
    hp = loc.params.hypotheses
    sigma2 = max(best.rss / max(2 * best.n_explained - 6, 1), 1e-12)
    hints = {k: loc.request.get(k) for k in ("z_toward", "x_toward", "near") if loc.request.get(k) is not None}
    out = []
    for i, h in enumerate(rep.hypotheses):
        rel = ref.inverse() @ h.pose
        angle = float(rel.rotation_angle_deg)
        penalty = int(rep.penalties[i])
        if i == rep.chosen:
            outcome = "reported"
            if len(rep.remaining) == 1:
                why = "the images favour it: fewest unexplained centres and dark crossings, then smallest residuals"
            else:
                why = f"chosen by {_hint_names(rep.decided_by)} among the poses the images allow"
        elif i not in rep.remaining:
            outcome = "excluded by the images"
            d_pen = penalty - int(rep.penalties[rep.best])
            d_chi = (h.rss - best.rss) / sigma2
            if d_pen >= hp.penalty_margin:
                why = (f"explains {d_pen} fewer centre(s) or dark crossing(s) than the best pose "
                       f"(penalty {penalty} against {int(rep.penalties[rep.best])}; {hp.penalty_margin} excludes)")
            elif d_chi >= hp.chi2_margin:
                why = (f"fits the same centres worse: residual sum of squares {d_chi:.1f} noise variances above "
                       f"the best pose's ({hp.chi2_margin:g} excludes)")
            else:
                why = "the same pose as another hypothesis"
        elif rep.chosen is not None:
            outcome = "excluded by a hint"
            why = _hint_angles(h.pose, hints) + f"; {_hint_names(rep.decided_by)} decided against it"
        else:
            outcome = "not excluded"
            why = "neither the images nor the hints exclude it: " + (_hint_angles(h.pose, hints) or "no hint given")
        out.append({
            "symmetry": "as fitted" if h.symmetry is None else h.symmetry.describe(),
            "rotation_from_reported_deg": _num(angle),
            "explained_centres": int(h.n_explained),
            "absent_crossings": int(h.n_absent),
            "penalty": penalty,
            "excluded_by_images": i not in rep.remaining,
            "outcome": outcome,
            "why": why,
        })
    return out


def _hint_names(decided_by: str) -> str:
    names = [f"--{n.replace('_', '-')}" for n in (decided_by or "").split(",") if n]
    return " and ".join(names) if names else "the hints"


def _hint_angles(pose, hints: dict) -> str:
    """How far this pose's frame axes are from the hinted directions (degrees)."""
    from .hypotheses import direction_vector

    parts = []
    for key, axis in (("z_toward", 2), ("x_toward", 0)):
        if key in hints:
            try:
                v = direction_vector(hints[key], key)
            except ValueError:
                continue
            a = float(np.degrees(np.arccos(np.clip(pose.rotation[:, axis] @ v, -1.0, 1.0))))
            parts.append(f"frame +{'zx'[axis == 0]} {a:.0f} deg from {hints[key]}")
    if "near" in hints:
        parts.append(f"near pose given ({hints['near']})")
    return ", ".join(parts)


def _hypotheses_dict(loc: Localization) -> dict | None:
    """Every pose the frame's symmetries allowed, with its evidence (JSON)."""
    rep = loc.hypotheses
    if rep is None:
        return None
    return {"decided_by": rep.decided_by or None, "chosen": rep.chosen, "alternatives": hypothesis_rows(loc)}


def outlier_text(loc: Localization) -> str:
    """The centres the fit left out, by slice: ``"slice 5: P3 1.21 mm, D2 0.98 mm; ..."``
    (``""`` when none)."""
    by_slice: dict[int, list[str]] = {}
    for f in sorted(loc.fiducials, key=lambda f: (f.slice, f.tube)):
        if not f.inlier:
            by_slice.setdefault(f.slice, []).append(f"{f.tube} {f.residual_mm:.2f} mm")
    return "; ".join(f"slice {k}: {', '.join(v)}" for k, v in by_slice.items())


def warning_texts(loc: Localization) -> list[str]:
    """The warnings, the outlier warning completed with the centres it means."""
    out = []
    named = outlier_text(loc)
    for w in loc.warnings:
        if named and "rejected as outliers" in w:
            w = f"{w}: {named}"
        out.append(w)
    return out


def _uncertainty_dict(loc: Localization) -> dict | None:
    u = getattr(loc, "uncertainty", None)
    return u.to_dict() if u is not None and loc.ok else None


def result_json(loc: Localization, source: str = "", style: str = "python") -> str:
    return json.dumps(result_dict(loc, source, style), indent=2) + "\n"
