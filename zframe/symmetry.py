"""Exact and partial symmetries of a frame model, computed from its tube geometry.

A symmetry here is a rigid motion ``S`` of frame space (frame mm -> frame mm) that
carries some of the model's tube lines onto tube lines. Images show only where tube
axes cross the slices, so if the tubes seen in a scan all lie in the domain of ``S``,
the poses ``P`` and ``P @ S.inverse()`` explain the same blobs equally well: the
images alone cannot tell them apart. ``S`` is **exact** when it maps every tube (the
z001 frame's 180 degree turn about its y axis), **partial** when some tube goes
nowhere (z001 turned 90 degrees about z maps six of its seven tubes onto tubes: with
one diagonal empty or outside the field of view, the two poses explain the rest
identically).

Computed, not listed by hand, so that any model made of parallel tubes (along frame
z) and diagonal tubes works:

1. The parallel tubes cross a plane of constant frame z in a 2D point pattern. Any
   rigid motion carrying parallel lines onto parallel lines keeps frame z up to sign,
   so it acts on that pattern as a 2D rotation (z kept) or a 2D reflection (z
   reversed: a 180 degree turn about a horizontal axis). Every pair of parallel tubes
   carried onto a pair at the same distance fixes one candidate of each kind.
2. The frame-z shift is left free by parallel tubes; a diagonal carried into the
   vertical plane of another diagonal fixes it. Each distinct shift is one candidate.
3. A candidate is kept when it maps at least ``min_parallel`` parallel and
   ``min_diagonal`` diagonal tubes onto tube lines, each tube's two end points within
   ``tol_mm`` of the target line.

Examples
--------
>>> from zframe.geometry import load_frame
>>> syms = frame_symmetries(load_frame("z001"))
>>> [s.describe() for s in syms if s.exact]
['180 deg about frame axis (0, 1, 0)']
>>> sorted({s.missing_names(load_frame("z001"))[0] for s in syms if not s.exact})
['P2', 'P4', 'P6']
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from itertools import permutations

import numpy as np

from .geometry import FrameModel
from .plane import cross3
from .transform import RigidTransform

__all__ = ["Symmetry", "frame_symmetries"]


@dataclass(frozen=True)
class Symmetry:
    """A rigid motion of frame space carrying some tube lines onto tube lines.

    Attributes
    ----------
    transform : RigidTransform
        ``S``: frame mm -> frame mm.
    mapping : tuple of (int or None)
        ``mapping[i] = j`` when ``S`` carries tube ``i``'s line onto tube ``j``'s line;
        ``None`` when it carries it onto no tube.
    error_mm : float
        Largest distance of a mapped tube's end point from its target line, mm.
    """

    transform: RigidTransform
    mapping: tuple
    error_mm: float = 0.0

    @property
    def domain(self) -> frozenset:
        """Indices of the tubes carried onto tubes."""
        return frozenset(i for i, j in enumerate(self.mapping) if j is not None)

    @property
    def exact(self) -> bool:
        """Every tube is carried onto a tube."""
        return all(j is not None for j in self.mapping)

    @property
    def angle_deg(self) -> float:
        return self.transform.rotation_angle_deg

    @property
    def axis(self) -> np.ndarray:
        """Unit rotation axis (frame coordinates); +z for a pure shift."""
        v = self.transform.as_rotvec()
        n = float(np.linalg.norm(v))
        return v / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])

    def missing_names(self, frame: FrameModel) -> list[str]:
        """Names of the tubes ``S`` carries onto no tube (empty for an exact symmetry)."""
        return [frame.tubes[i].name for i, j in enumerate(self.mapping) if j is None]

    def describe(self) -> str:
        """``"90 deg about frame axis (0, 0, 1)"``: the turn (right-handed, signed) about
        the axis written with its largest component positive."""
        ax, angle = self.axis, self.angle_deg
        if ax[np.argmax(np.abs(ax))] < 0:
            ax, angle = -ax, -angle
        if abs(abs(angle) - 180.0) < 1e-6:
            angle = 180.0
        pretty = ", ".join(f"{v:.3g}" if abs(v) > 1e-9 else "0" for v in np.round(ax, 3))
        if abs(angle) < 1e-6:
            return f"a shift of {np.linalg.norm(self.transform.translation):.1f} mm"
        return f"{angle:.0f} deg about frame axis ({pretty})"


def _xy_at(frame: FrameModel, z: float) -> np.ndarray:
    """Where each tube's line meets the plane frame z = ``z`` (parallel tubes), xy mm."""
    s, d = frame.starts, frame.directions
    lam = (z - s[:, 2]) / np.where(np.abs(d[:, 2]) > 1e-12, d[:, 2], np.nan)
    return (s + lam[:, None] * d)[:, :2]


def _map_tubes(frame: FrameModel, s: RigidTransform, tol_mm: float) -> tuple[list, float]:
    """For each tube, the tube whose line ``s`` carries it onto (or None), and the error."""
    ends = np.stack([s.apply(frame.starts), s.apply(frame.ends)], axis=1)  # (n, 2, 3)
    # err[i, j]: the farther of tube i's two mapped end points from tube j's line.
    w = ends[:, None, :, :] - frame.starts[None, :, None, :]  # (n, n, 2, 3)
    d = frame.directions[None, :, None, :]
    dist = np.linalg.norm(w - (w * d).sum(-1, keepdims=True) * d, axis=-1).max(-1)
    kinds = np.array([t.is_parallel for t in frame.tubes])
    dist[kinds[:, None] != kinds[None, :]] = np.inf
    best = dist.argmin(1)
    err = dist[np.arange(len(best)), best]
    mapping = [int(j) if e <= tol_mm else None for j, e in zip(best, err)]
    ok = err <= tol_mm
    return mapping, float(err[ok].max()) if ok.any() else 0.0


def _candidate_linear_maps(frame: FrameModel, tol_mm: float, z0: float):
    """2D rotations / reflections (as 3D linear parts) and xy shifts that carry a pair of
    parallel tubes onto a pair of parallel tubes at the same distance."""
    par = [i for i, t in enumerate(frame.tubes) if t.is_parallel]
    q = _xy_at(frame, z0)
    out = []
    keys: set = set()
    for a, b in permutations(par, 2):
        for c, d in permutations(par, 2):
            u, v = q[b] - q[a], q[d] - q[c]
            if abs(np.linalg.norm(u) - np.linalg.norm(v)) > tol_mm or np.linalg.norm(u) < 1e-6:
                continue
            ang = np.arctan2(v[1], v[0]) - np.arctan2(u[1], u[0])
            rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
            # Reflection across the line along v through the origin, after aligning u with v.
            phi = np.arctan2(v[1], v[0])
            refl = np.array([[np.cos(2 * phi), np.sin(2 * phi)], [np.sin(2 * phi), -np.cos(2 * phi)]]) @ rot
            for m2, zsign in ((rot, 1.0), (refl, -1.0)):
                lin = np.eye(3)
                lin[:2, :2] = m2
                lin[2, 2] = zsign
                mid_src, mid_dst = (q[a] + q[b]) / 2, (q[c] + q[d]) / 2
                t_xy = mid_dst - m2 @ mid_src
                # Many pairs give the same motion: keep one (rounded to 0.01 deg / tol/4).
                key = (zsign, round(float(np.degrees(np.arctan2(m2[1, 0], m2[0, 0]))) * 100),
                       *np.round(t_xy / max(tol_mm / 4, 1e-6)).astype(int).tolist())
                if key not in keys:
                    keys.add(key)
                    out.append((lin, t_xy))
    return out


def _z_shifts(frame: FrameModel, lin: np.ndarray, t_xy: np.ndarray, z0: float, tol_mm: float) -> list[float]:
    """Frame-z shifts that carry some diagonal onto another diagonal's line."""
    diag = [i for i, t in enumerate(frame.tubes) if not t.is_parallel]
    shifts = []
    for i in diag:
        p = lin @ frame.starts[i] + np.array([t_xy[0], t_xy[1], (1 - lin[2, 2]) * z0])
        d = lin @ frame.directions[i]
        for j in diag:
            pj, dj = frame.starts[j], frame.directions[j]
            if np.linalg.norm(cross3(d, dj)) > 1e-3:
                continue
            dxy = dj[:2]
            n2 = float(dxy @ dxy)
            if n2 < 1e-12:
                continue
            s = float((p[:2] - pj[:2]) @ dxy / n2)
            if np.linalg.norm(pj[:2] + s * dxy - p[:2]) > tol_mm:
                continue
            shifts.append(float(pj[2] + s * dj[2] - p[2]))
    shifts.sort()
    clustered: list[float] = []
    for z in shifts:
        if not clustered or z - clustered[-1] > tol_mm:
            clustered.append(z)
    return clustered


@lru_cache(maxsize=64)
def _cached(frame: FrameModel, tol_mm: float, min_parallel: int, min_diagonal: int):
    # FrameModel is immutable and hashed by identity: one computation per model object.
    return _compute(frame, tol_mm, min_parallel, min_diagonal)


def frame_symmetries(frame: FrameModel, tol_mm: float = 2.0, min_parallel: int = 3,
                     min_diagonal: int = 1) -> tuple[Symmetry, ...]:
    """Every rigid motion of frame space carrying enough tube lines onto tube lines.

    Parameters
    ----------
    frame : FrameModel
    tol_mm : float
        A tube is carried onto a line when both its end points land within this
        distance of it (mm). Loose on purpose: a near-symmetry that fits within a couple
        of millimetres must be weighed by the evidence, not ignored.
    min_parallel, min_diagonal : int
        Fewest parallel / diagonal tubes a motion must carry onto tubes to be listed
        (the matcher needs three parallel tubes and one diagonal to see a frame).

    Returns
    -------
    tuple of Symmetry
        Without the identity; exact symmetries first, then by decreasing domain size.
    """
    return _cached(frame, float(tol_mm), int(min_parallel), int(min_diagonal))


def _compute(frame: FrameModel, tol_mm: float, min_parallel: int, min_diagonal: int) -> tuple[Symmetry, ...]:
    z0 = float(frame.centre[2])
    found: list[Symmetry] = []
    seen: list[tuple[np.ndarray, np.ndarray]] = []
    for lin, t_xy in _candidate_linear_maps(frame, tol_mm, z0):
        for tz in _z_shifts(frame, lin, t_xy, z0, tol_mm):
            t = np.array([t_xy[0], t_xy[1], (1 - lin[2, 2]) * z0 + tz])
            if np.allclose(lin, np.eye(3), atol=1e-9) and np.abs(t).max() < 1e-6:
                continue  # the identity
            if any(np.abs(lin - a).max() < 1e-3 and np.abs(t - b).max() < tol_mm / 4 for a, b in seen):
                continue
            seen.append((lin, t))
            s = RigidTransform(lin, t)
            mapping, err = _map_tubes(frame, s, tol_mm)
            n_par = sum(j is not None and frame.tubes[i].is_parallel for i, j in enumerate(mapping))
            n_diag = sum(j is not None and not frame.tubes[i].is_parallel for i, j in enumerate(mapping))
            if n_par < min_parallel or n_diag < min_diagonal:
                continue
            targets = [j for j in mapping if j is not None]
            if len(set(targets)) != len(targets):
                continue
            found.append(Symmetry(s, tuple(mapping), float(err)))
    found.sort(key=lambda s: (not s.exact, -len(s.domain), s.angle_deg))
    return tuple(found)
