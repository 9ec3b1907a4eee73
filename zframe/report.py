"""Turn a :class:`~zframe.localization.Localization` into what people read and files
other programs load: a short text summary, the JSON result, the 4x4 matrix text.

Last stage of the pipeline; nothing here changes a result.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from .localization import Localization

__all__ = ["matrix_text", "result_dict", "result_json", "slice_ranges", "summary_text", "uncertainty_lines"]


def matrix_text(matrix: np.ndarray) -> str:
    """A 4x4 matrix as four lines of space-separated numbers (mm for the translation)."""
    m = np.asarray(matrix, float)
    return "\n".join(" ".join(f"{v: .9f}" for v in row) for row in m) + "\n"


def _euler_text(pose) -> str:
    rx, ry, rz = np.degrees(_xyz_angles(pose.rotation))
    return f"rotations about LPS x, y, z (extrinsic, deg): {rx:+.3f} {ry:+.3f} {rz:+.3f}"


def _xyz_angles(r: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(r).as_euler("xyz")


def summary_text(loc: Localization, source: str = "") -> str:
    """A few human lines: status, pose (LPS and RAS), residuals, slices, warnings."""
    lines = []
    head = f"zframe: {source}" if source else "zframe"
    if loc.ok:
        lines.append(f"{head}: frame {loc.frame} localized ({loc.method}, {loc.centre_method} centres)")
    else:
        lines.append(f"{head}: FAILED: {loc.error}")
    if loc.pose is not None:
        t = loc.pose.translation
        tr = loc.frame_to_ras.translation
        label = "pose" if loc.ok else "rejected pose (do not use)"
        lines.append(f"  {label}: frame origin at LPS ({t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}) mm"
                     f" = RAS ({tr[0]:.3f}, {tr[1]:.3f}, {tr[2]:.3f}) mm")
        lines.append(f"  {_euler_text(loc.pose)}; frame z axis in LPS {np.round(loc.pose.rotation[:, 2], 4).tolist()}")
        lines.append("  frame -> LPS matrix:")
        lines.extend("    " + row for row in matrix_text(loc.pose.matrix).splitlines())
    if loc.residual_rms_mm is not None:
        n_in = sum(f.inlier for f in loc.fiducials)
        lines.append(f"  in-plane residuals: RMS {loc.residual_rms_mm:.3f} mm, max {loc.residual_max_mm:.3f} mm, "
                     f"{n_in} of {len(loc.fiducials)} centres used")
    lines.extend(uncertainty_lines(loc))
    lines.append(f"  slices used: {slice_ranges(loc.slices_used) or 'none'}")
    for w in loc.warnings:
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


def slice_ranges(idx) -> str:
    """Slice indices as ranges, e.g. ``"2-5, 8"`` (sorted; ``""`` for none).

    Examples
    --------
    >>> slice_ranges([8, 2, 3, 4, 5])
    '2-5, 8'
    """
    idx = sorted(int(i) for i in idx)
    out, start, prev = [], None, None
    for i in idx:
        if start is None:
            start = prev = i
        elif i == prev + 1:
            prev = i
        else:
            out.append(f"{start}" if start == prev else f"{start}-{prev}")
            start = prev = i
    if start is not None:
        out.append(f"{start}" if start == prev else f"{start}-{prev}")
    return ", ".join(out)


def result_dict(loc: Localization, source: str = "") -> dict:
    """The JSON result (see the README's CLI contract). Matrices are nested lists."""
    return {
        "status": "ok" if loc.ok else "failed",
        "error": loc.error,
        "input": source,
        "frame": loc.frame,
        "method": loc.method,
        "centre_method": loc.centre_method,
        "frame_to_lps": None if loc.pose is None or not loc.ok else loc.pose.matrix.tolist(),
        "frame_to_ras": None if loc.pose is None or not loc.ok else loc.frame_to_ras.matrix.tolist(),
        "rejected_frame_to_lps": loc.pose.matrix.tolist() if loc.pose is not None and not loc.ok else None,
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
             "reason": s.reason}
            for s in loc.slice_status
        ],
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


def _num(v):
    if v is None:
        return None
    v = float(v)
    return round(v, 6) if np.isfinite(v) else None


def _hypotheses_dict(loc: Localization) -> dict | None:
    """Every pose the frame's symmetries allowed, with its evidence (JSON)."""
    rep = loc.hypotheses
    if rep is None:
        return None
    ref = rep.hypotheses[rep.chosen if rep.chosen is not None else rep.best].pose
    out = []
    for i, h in enumerate(rep.hypotheses):
        rel = ref.inverse() @ h.pose
        out.append({
            "symmetry": "as fitted" if h.symmetry is None else h.symmetry.describe(),
            "rotation_from_reported_deg": _num(rel.rotation_angle_deg),
            "explained_centres": h.n_explained,
            "absent_crossings": h.n_absent,
            "penalty": rep.penalties[i],
            "excluded_by_images": i not in rep.remaining,
        })
    return {"decided_by": rep.decided_by or None, "chosen": rep.chosen, "alternatives": out}


def _uncertainty_dict(loc: Localization) -> dict | None:
    u = getattr(loc, "uncertainty", None)
    return u.to_dict() if u is not None and loc.ok else None


def result_json(loc: Localization, source: str = "") -> str:
    return json.dumps(result_dict(loc, source), indent=2) + "\n"
