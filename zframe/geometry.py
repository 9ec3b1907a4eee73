"""Z-frame models and the line / plane geometry they need.

A frame model is a named set of straight tubes, each given by its axis start and end
points in **frame coordinates** (mm) and an inner radius. Models are data files in
``phantoms/frames/`` (shipped inside the package as ``zframe._phantoms.frames``);
:func:`load_frame` takes a model name (``"z001"``) or a path to a JSON file.

Tubes whose axis runs along the frame's +z axis are ``parallel``; the others are
``diagonal``. The matcher and the single-image solver rely on that split.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property, lru_cache
from importlib import resources
from pathlib import Path

import numpy as np

from .transform import RigidTransform

__all__ = [
    "FrameModel",
    "Tube",
    "available_frames",
    "fit_line_3d",
    "line_plane_intersection",
    "load_frame",
]

_PARALLEL_TOL = 1e-6


@dataclass(frozen=True)
class Tube:
    """One straight fiducial tube of a frame model.

    Attributes
    ----------
    name : str
        Label, e.g. ``"P1"``.
    start, end : (3,) ndarray
        Axis end points in frame coordinates, mm.
    radius_mm : float
        Inner (fluid) radius, mm.
    """

    name: str
    start: np.ndarray
    end: np.ndarray
    radius_mm: float

    @cached_property
    def direction(self) -> np.ndarray:
        """Unit vector from start to end (frame coordinates)."""
        d = np.asarray(self.end, float) - np.asarray(self.start, float)
        return d / np.linalg.norm(d)

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(np.asarray(self.end, float) - np.asarray(self.start, float)))

    @cached_property
    def is_parallel(self) -> bool:
        """True when the tube axis runs along the frame's z axis."""
        d = self.direction
        return bool(abs(abs(d[2]) - 1.0) < _PARALLEL_TOL)


@dataclass(frozen=True)
class FrameModel:
    """A rigid set of fiducial tubes, in frame coordinates (mm).

    Examples
    --------
    >>> frame = load_frame("z001")
    >>> frame.name, len(frame.tubes), [t.name for t in frame.parallel_tubes]
    ('z001', 7, ['P1', 'P3', 'P5', 'P7'])
    """

    name: str
    tubes: tuple[Tube, ...]
    description: str = ""

    @property
    def tube_names(self) -> list[str]:
        return [t.name for t in self.tubes]

    @property
    def parallel_tubes(self) -> list[Tube]:
        return [t for t in self.tubes if t.is_parallel]

    @property
    def diagonal_tubes(self) -> list[Tube]:
        return [t for t in self.tubes if not t.is_parallel]

    @cached_property
    def starts(self) -> np.ndarray:
        """(n_tubes, 3) axis start points, frame coordinates, mm."""
        return _readonly(np.array([t.start for t in self.tubes], float))

    @cached_property
    def ends(self) -> np.ndarray:
        """(n_tubes, 3) axis end points, frame coordinates, mm."""
        return _readonly(np.array([t.end for t in self.tubes], float))

    @cached_property
    def directions(self) -> np.ndarray:
        """(n_tubes, 3) unit axis directions, frame coordinates."""
        return _readonly(np.array([t.direction for t in self.tubes], float))

    @cached_property
    def radii_mm(self) -> np.ndarray:
        return _readonly(np.array([t.radius_mm for t in self.tubes], float))

    @property
    def centre(self) -> np.ndarray:
        """Centre of the tubes' bounding box, frame coordinates, mm."""
        pts = np.vstack([self.starts, self.ends])
        return (pts.min(0) + pts.max(0)) / 2.0

    @property
    def z_range_mm(self) -> tuple[float, float]:
        pts = np.vstack([self.starts, self.ends])
        return float(pts[:, 2].min()), float(pts[:, 2].max())

    @cached_property
    def _symmetries(self) -> list[tuple[RigidTransform, list[int]]]:
        return self._find_symmetries(1e-6)

    def symmetries(self, tol_mm: float = 1e-6) -> list[tuple[RigidTransform, list[int]]]:
        """Rigid motions ``S`` (frame -> frame) that map the set of tube lines onto itself.

        Returns ``(S, perm)`` pairs, identity first, where tube ``i`` is carried onto the
        line of tube ``perm[i]``. Images cannot tell pose ``P`` from ``P @ S``: the
        localizer uses this list to offer the twin poses and pick one by a direction
        hint. Candidates tried are the 180 degree turns about the axes through the frame
        centre (enough for the rectangular frames zframe ships; a model with no such
        symmetry gets only the identity).
        """
        if tol_mm == 1e-6:
            return self._symmetries
        return self._find_symmetries(tol_mm)

    def _find_symmetries(self, tol_mm: float) -> list[tuple[RigidTransform, list[int]]]:
        c = self.centre
        out: list[tuple[RigidTransform, list[int]]] = [
            (RigidTransform.identity(), list(range(len(self.tubes))))
        ]
        for axis in range(3):
            diag = -np.ones(3)
            diag[axis] = 1.0
            rot = np.diag(diag)
            s = RigidTransform(rot, c - rot @ c)
            perm = []
            for t in self.tubes:
                a, b = s.apply(t.start), s.apply(t.end)
                match = [
                    j
                    for j, u in enumerate(self.tubes)
                    if _segments_same_line(a, b, u.start, u.end, tol_mm)
                ]
                if len(match) != 1:
                    break
                perm.append(match[0])
            else:
                if sorted(perm) == list(range(len(self.tubes))):
                    out.append((s, perm))
        return out

    def crossings_frame(self, plane_point_frame, plane_normal_frame) -> np.ndarray:
        """Where each tube axis (as an infinite line) meets a plane, frame coordinates.

        Returns an ``(n_tubes, 3)`` array; rows are NaN for tubes parallel to the plane.
        """
        return np.array(
            [
                line_plane_intersection(t.start, t.direction, plane_point_frame, plane_normal_frame)
                for t in self.tubes
            ]
        )


def _readonly(a: np.ndarray) -> np.ndarray:
    # Cached arrays are shared by every caller: make them immutable.
    a.setflags(write=False)
    return a


def _segments_same_line(a, b, c, d, tol):
    # Same segment regardless of direction.
    return (np.allclose(a, c, atol=tol) and np.allclose(b, d, atol=tol)) or (
        np.allclose(a, d, atol=tol) and np.allclose(b, c, atol=tol)
    )


def _frames_package():
    return resources.files("zframe._phantoms").joinpath("frames")


def available_frames() -> list[str]:
    """Names of the frame models shipped with zframe."""
    return sorted(p.name[:-5] for p in _frames_package().iterdir() if p.name.endswith(".json"))


def load_frame(name_or_path: str | Path | FrameModel) -> FrameModel:
    """Load a frame model by shipped name (``"z001"``) or from a JSON file path.

    Raises ``ValueError`` with the list of known models when the name is unknown, and
    naming the file and field when a JSON file is malformed.
    """
    if isinstance(name_or_path, FrameModel):
        return name_or_path
    text = str(name_or_path)
    path = Path(text)
    if path.suffix.lower() == ".json" or path.exists():
        if not path.is_file():
            raise ValueError(f"frame model file not found: {path}")
        source = str(path)
        raw = path.read_text(encoding="utf-8")
    else:
        return _load_shipped_frame(text)
    try:
        data = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise ValueError(f"frame model {source}: not valid JSON ({exc})") from None
    return frame_from_dict(data, source=source)


@lru_cache(maxsize=32)
def _load_shipped_frame(name: str) -> FrameModel:
    # Shipped models are read-only package data and FrameModel is immutable: memoize,
    # so that repeated localizations do not re-derive the model's symmetries.
    res = _frames_package().joinpath(f"{name}.json")
    if not res.is_file():
        raise ValueError(
            f"unknown frame model {name!r}; shipped models: {', '.join(available_frames())} "
            "(or give a path to a JSON frame file)"
        )
    try:
        data = json.loads(res.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"frame model {name} (shipped): not valid JSON ({exc})") from None
    return frame_from_dict(data, source=f"{name} (shipped)")


def frame_from_dict(data: dict, source: str = "<dict>") -> FrameModel:
    """Build a :class:`FrameModel` from its JSON dictionary (see ``phantoms/frames``)."""
    try:
        default_r = float(data.get("tube_radius_mm", 3.0))
        tubes = []
        for i, t in enumerate(data["tubes"]):
            start = np.array(t["start"], float)
            end = np.array(t["end"], float)
            if start.shape != (3,) or end.shape != (3,) or np.allclose(start, end):
                raise ValueError(f"tube {i}: start and end must be two distinct 3D points")
            tube = Tube(str(t.get("name", f"T{i + 1}")), start, end, float(t.get("radius_mm", default_r)))
            declared = t.get("kind")
            if declared is not None and declared not in ("parallel", "diagonal"):
                raise ValueError(f"tube {tube.name}: kind must be 'parallel' or 'diagonal'")
            if declared is not None and (declared == "parallel") != tube.is_parallel:
                raise ValueError(
                    f"tube {tube.name}: declared {declared!r} but its axis "
                    f"{'is' if tube.is_parallel else 'is not'} along frame z"
                )
            tubes.append(tube)
        frame = FrameModel(str(data.get("name", source)), tuple(tubes), str(data.get("description", "")))
    except (KeyError, TypeError) as exc:
        raise ValueError(f"frame model {source}: missing or malformed field {exc}") from None
    except ValueError as exc:
        raise ValueError(f"frame model {source}: {exc}") from None
    if len(frame.parallel_tubes) < 3:
        raise ValueError(
            f"frame model {source}: needs at least 3 tubes along frame z (found "
            f"{len(frame.parallel_tubes)}) for the slice-pattern matcher"
        )
    return frame


def line_plane_intersection(line_point, line_dir, plane_point, plane_normal) -> np.ndarray:
    """Point where an infinite line meets a plane (any common space, mm).

    Returns ``[nan, nan, nan]`` when the line is parallel to the plane.

    >>> line_plane_intersection([0, 0, 0], [0, 0, 1], [0, 0, 5], [0, 0, 1]).tolist()
    [0.0, 0.0, 5.0]
    """
    p0 = np.asarray(line_point, float)
    d = np.asarray(line_dir, float)
    n = np.asarray(plane_normal, float)
    denom = d @ n
    if abs(denom) < 1e-12:
        return np.full(3, np.nan)
    s = ((np.asarray(plane_point, float) - p0) @ n) / denom
    return p0 + s * d


def fit_line_3d(points) -> tuple[np.ndarray, np.ndarray]:
    """Total-least-squares 3D line through points (N >= 2, any space, mm).

    Returns ``(centroid, unit_direction)``; the direction is the principal axis.
    """
    p = np.asarray(points, float)
    if p.ndim != 2 or p.shape[0] < 2:
        raise ValueError("need at least 2 points to fit a line")
    c = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - c, full_matrices=False)
    return c, vt[0]
