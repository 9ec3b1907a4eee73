"""Labelled centres: the data every pose solver works on.

Stage 3 of the pipeline: detections (pixels of each slice) + tube labels ->
:class:`Observations`, one row per (slice, tube) centre, all in LPS mm, each with the
plane it was measured in. Built in one place (:func:`from_labels`) from the slices'
:class:`~zframe.plane.SlicePlane`, so pixel -> mm -> LPS is never rewritten.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .plane import SlicePlane

__all__ = ["Observations", "from_labels"]


@dataclass(frozen=True, eq=False)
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
    candidate : (N,) int, optional
        Index of the centre's blob in its slice's ``SliceDetections.blobs``.
    """

    slice_index: np.ndarray
    tube: np.ndarray
    centre_lps: np.ndarray
    plane_point_lps: np.ndarray
    u_dir: np.ndarray
    v_dir: np.ndarray
    cov_uv: np.ndarray | None = None
    candidate: np.ndarray | None = None

    @cached_property
    def normal(self) -> np.ndarray:
        """(N, 3) unit slice normals, ``u_dir x v_dir``."""
        u, v = self.u_dir, self.v_dir
        n = np.stack([u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1], u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2],
                      u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]], axis=1)
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def __len__(self) -> int:
        return len(self.tube)

    @property
    def slices(self) -> list[int]:
        """Sorted distinct slice indices."""
        return sorted({int(k) for k in self.slice_index})

    @property
    def tubes_seen(self) -> frozenset:
        """Indices of the tubes with at least one centre."""
        return frozenset(int(t) for t in self.tube)

    def select(self, mask) -> Observations:
        """The rows picked by a boolean mask or an index array."""
        m = np.asarray(mask)
        out = Observations(
            self.slice_index[m], self.tube[m], self.centre_lps[m], self.plane_point_lps[m],
            self.u_dir[m], self.v_dir[m], None if self.cov_uv is None else self.cov_uv[m],
            None if self.candidate is None else self.candidate[m],
        )
        return self._normals_to(out, m)

    def with_tubes(self, tube) -> Observations:
        """The same observations relabelled with other tube indices."""
        out = Observations(self.slice_index, np.asarray(tube, int), self.centre_lps, self.plane_point_lps,
                           self.u_dir, self.v_dir, self.cov_uv, self.candidate)
        return self._normals_to(out, slice(None))

    def _normals_to(self, other: Observations, rows) -> Observations:
        """``other`` (rows ``rows`` of these) with these normals' rows, when already
        computed: each row's normal is its own (the same values as computing them)."""
        if "normal" in self.__dict__:
            other.__dict__["normal"] = self.__dict__["normal"][rows]
        return other

    @classmethod
    def concat(cls, parts) -> Observations:
        """The rows of several :class:`Observations` one after the other (covariances
        kept only when every part has them)."""
        parts = [p for p in parts if p is not None]
        if not parts:
            return from_labels({}, {}, {})
        if len(parts) == 1:
            return parts[0]
        cov = None if any(p.cov_uv is None for p in parts) else np.concatenate([p.cov_uv for p in parts])
        cand = None if any(p.candidate is None for p in parts) else np.concatenate([p.candidate for p in parts])
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                     ("slice_index", "tube", "centre_lps", "plane_point_lps", "u_dir", "v_dir")), cov, cand)

    def labels(self) -> frozenset:
        """``{(slice, tube, candidate)}``: what was labelled, for comparing labellings."""
        cand = self.candidate if self.candidate is not None else np.full(len(self), -1)
        return frozenset(zip(self.slice_index.tolist(), self.tube.tolist(), cand.tolist()))


def from_labels(planes: Mapping[int, SlicePlane], detections: Mapping, labels: Mapping[int, Sequence]) -> Observations:
    """Observations from each slice's labels.

    Parameters
    ----------
    planes : mapping slice -> SlicePlane
    detections : mapping slice -> SliceDetections
        Blobs with ``centre_rc`` (pixels) and optional ``centre_cov_rc`` (pixels^2).
    labels : mapping slice -> sequence
        For each model tube (model order), the index of its blob in that slice, or None.

    Returns
    -------
    Observations
        Rows ordered by slice, then tube.
    """
    ks, ts, cs, rcs, covs = [], [], [], [], []
    order = sorted(labels)
    for k in order:
        blobs = detections[k].blobs
        for ti, ci in enumerate(labels[k]):
            if ci is not None:
                b = blobs[ci]
                ks.append(k)
                ts.append(ti)
                cs.append(int(ci))
                rcs.append(b.centre_rc)
                covs.append(b.centre_cov_rc)
    if not ks:
        empty3 = np.zeros((0, 3))
        return Observations(np.zeros(0, int), np.zeros(0, int), empty3, empty3, empty3, empty3, None,
                            np.zeros(0, int))
    used = sorted(set(ks))
    row = np.searchsorted(used, ks)
    origin = np.array([planes[k].origin_lps for k in used])[row]
    u = np.array([planes[k].u_dir for k in used])[row]
    v = np.array([planes[k].v_dir for k in used])[row]
    spacing = np.array([planes[k].spacing_mm for k in used], float)[row]  # (row, column) mm
    rc = np.asarray(rcs, float)
    centre = origin + (rc[:, 1] * spacing[:, 1])[:, None] * u + (rc[:, 0] * spacing[:, 0])[:, None] * v
    cov = None
    if not any(c is None for c in covs):
        j = np.zeros((len(ks), 2, 2))  # pixel (r, c) -> (u, v) mm, as SlicePlane.cov_pixel_to_uv
        j[:, 0, 1], j[:, 1, 0] = spacing[:, 1], spacing[:, 0]
        cov = j @ np.asarray(covs, float) @ np.transpose(j, (0, 2, 1))
    return Observations(np.array(ks, int), np.array(ts, int), centre, origin, u, v, cov, np.array(cs, int))
