"""Synthetic MR images of a Z-frame with a known pose (the ground truth of every test).

A :class:`Scenario` holds every parameter of a phantom: the frame model and its pose
(frame -> DICOM patient **LPS**, mm), the slice geometry (orientation, matrix, pixel
spacing, thickness, gap, slice profile) and the imaging effects (in-plane blur, coil
shading, Rician noise, tissue background, air bubbles, partial or missing tubes,
distractor blobs). :func:`render` turns a scenario and a seed into a :class:`Phantom`:
an image :class:`~zframe.volume.Volume` plus ``truth`` (what goes into ``truth.json``).
:func:`write_phantom` writes a DICOM series, optionally NIfTI, and ``truth.json``.

Physics
-------
Each voxel's fluid value is the **fraction of the voxel's volume** (pixel footprint
weighted by the slice profile across the slab) that lies inside fluid, integrated,
never point-sampled at the voxel centre:

- Across the slab (along the slice normal) the profile is integrated with ``subplanes``
  mid-point sub-planes (``rect`` profile) or a proportionally wider set of weighted
  sub-planes (``gaussian``-edged profile: a rectangle of the slice thickness convolved
  with a Gaussian of FWHM ``profile_edge_mm``; the weights are normalised so a voxel
  fully inside fluid is 1).
- Along the image rows (the column index ``c``) the integral is **exact**: each sample
  line (one per sub-plane and sub-row) meets a tube in one interval, computed
  analytically (cylinder quadratic, clipped by the two end caps; bubbles are sphere
  intervals subtracted from it), and each pixel receives the length of the overlap of
  that interval with its own footprint ``[c - 1/2, c + 1/2]``.
- Down the columns (the row index ``r``) ``subrows`` mid-point sub-rows per pixel.

Because the slab profile, the sub-plane set and the cylinder are all symmetric about
the centre-plane crossing, the intensity centroid of an unclipped tube is the axis
crossing of the slice's centre plane, for tilted and diagonal tubes alike; the
convergence of the integral with ``subrows`` / ``subplanes`` is measured in
``benchmarks/bench_phantom.py``.

The image is then ``shading * (signal * fluid + distractors + background * rest)``,
blurred in-plane by a Gaussian PSF (FWHM in mm, per pixel axis), and given Rician
magnitude noise ``|x + N(0, s) + i N(0, s)|`` with ``s = signal / snr``.

- Fluid fractions of tubes that overlap (shared corners of the frame) are clipped at 1.
- ``background`` is a uniform tissue level filling every part of a voxel that holds
  neither fluid nor a distractor (the frame body is not modelled separately; set
  ``background = 0`` for a frame imaged in air, as in the seed paper).
- Bubbles are spheres of air inside a tube, touching the wall on the side opposite to
  gravity: the centre is moved from the axis by ``radius - bubble radius`` along
  ``-gravity`` projected perpendicular to the tube (on the axis when the tube is
  vertical).
- Coil shading is ``1 + a * tanh(d / L)``, with ``d`` the signed distance (mm) of the
  voxel centre from the field-of-view centre along a random unit direction and ``L``
  half the in-plane field-of-view diagonal: smooth, within ``[1 - a, 1 + a]``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import shutil
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from scipy.ndimage import gaussian_filter
from scipy.spatial.transform import Rotation

from .errors import InputError
from .geometry import FrameModel, Tube, load_frame
from .transform import RigidTransform
from .volume import Volume

__all__ = [
    "Anatomy",
    "AsBuilt",
    "Bubble",
    "Distractor",
    "EndAir",
    "GradientWarp",
    "Phantom",
    "Scenario",
    "as_built_frame",
    "available_scenarios",
    "generate",
    "load_scenario",
    "parse_assignment",
    "render",
    "render_phantom",
    "scenario_from_dict",
    "write_phantom",
]

log = logging.getLogger(__name__)

_FWHM_TO_SIGMA = 1.0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))
_EPS = 1e-12
# Random streams of a seed besides the main one (pose, shading direction, noise, drawn in
# that order): each effect draws from its own, so that turning one on leaves every
# other draw of the seed unchanged.
_STREAM_ANATOMY = 1
_STREAM_END_AIR = 2
_STREAM_AS_BUILT = 3
# A crossing is "complete" (truth.json) when the slab holds its whole section to within
# this share of a full one (1 % ~ the integration's volume accuracy).
_COMPLETE_FILL_TOL = 0.01

# LPS (row_dir, col_dir) of the standard DICOM slice orientations.
_ORIENTATIONS = {
    "axial": ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    "coronal": ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0)),
    "sagittal": ((0.0, 1.0, 0.0), (0.0, 0.0, -1.0)),
}
_PROFILES = ("rect", "gaussian")


# ============================================================================ scenario


@dataclass(frozen=True)
class Bubble:
    """An air bubble (sphere) inside one tube.

    Attributes
    ----------
    tube : str
        Tube name, e.g. ``"P2"``.
    radius_mm : float
        Bubble radius, mm (at most the tube radius).
    at : float, optional
        Position of the bubble centre along the tube axis as a fraction of the tube
        length from its start point (0..1).
    at_mm : float, optional
        Same, as a distance from the start point in mm. Give exactly one of the two.
    length_mm : float, optional
        Straight length (mm) of an elongated air pocket: a capsule (a cylinder of
        ``radius_mm`` and this length along the tube axis, closed by two half-spheres),
        centred at ``at`` / ``at_mm``. 0 (default): a sphere. Its cross-sections are
        the crescents seen where air sits in a tube.
    """

    tube: str
    radius_mm: float
    at: float | None = None
    at_mm: float | None = None
    length_mm: float = 0.0


@dataclass(frozen=True)
class Distractor:
    """A fluid-filled sphere near the frame (e.g. a skin-marker capsule), or with
    ``end_mm`` a rod (e.g. a catheter or a marker line: a tube-like object that is not
    one of the frame's tubes).

    Attributes
    ----------
    centre_mm : (3,) tuple of float
        Centre of the sphere, or the rod's start, mm, in ``space`` coordinates.
    radius_mm : float
        Radius, mm.
    signal : float
        Signal relative to the tube fluid (1.0 = as bright as the tubes).
    space : str
        ``"frame"`` (moves with the frame) or ``"lps"`` (fixed in the patient).
    end_mm : (3,) tuple of float or None
        The rod's end, mm, in ``space`` coordinates (a capped cylinder from
        ``centre_mm`` to here); ``None``: a sphere.
    """

    centre_mm: tuple[float, float, float]
    radius_mm: float
    signal: float = 1.0
    space: str = "frame"
    end_mm: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class Anatomy:
    """Patient tissue beside the frame: two thighs with a fat rim, texture and vessels.

    The model of a clinical "cover template" scan: the frame sits between the patient's
    thighs, which show in gradient-echo images as large textured regions of muscle
    wrapped in a brighter rim of subcutaneous fat (about as bright as the tube fluid),
    crossed by small bright vessels. Each thigh is an elliptic cylinder along LPS z
    (patient superior), fixed in the patient (LPS), placed relative to the field-of-view
    centre (``fov_centre_lps``): centres at ``x = +-(gap_mm + semi_axes_mm[0])``,
    ``y = centre_y_mm``, so that each medial edge is ``gap_mm`` from the field-of-view
    centre and the lateral part leaves a field of view narrower than
    ``2 * (gap_mm + 2 * semi_axes_mm[0])``. Signals are relative to the tube fluid
    (``Scenario.signal``); lengths in mm. Drawn from the seed (a stream of its own, so
    that the pose and noise of a seed are unchanged): each thigh's centre moves by up to
    ``jitter_mm`` per axis and its semi-axes by up to ``jitter_mm``; the texture; the
    vessels.

    Attributes
    ----------
    gap_mm : float
        Distance (mm) from the field-of-view centre to each thigh's medial edge, along
        LPS x. The frame must fit in between (z001 reaches about 33 mm + pose offset).
    semi_axes_mm : (2,) tuple of float
        Outline semi-axes (x, y), mm.
    centre_y_mm : float
        LPS y of the thigh centres relative to the field-of-view centre, mm.
    muscle_signal, fat_signal : float
        Mean signal of muscle and of fat (fat rim and fat septa), relative to the fluid.
    fat_mm : float
        Thickness of the fat rim, mm.
    texture : float
        Relative standard deviation of the muscle signal (a smooth Gaussian random field).
    texture_mm : float
        Correlation length of the texture: standard deviation (mm) of the Gaussian
        kernel that smooths white noise into it.
    septa : float
        Share of the muscle turned into fat septa (bright streaks), 0..1: the voxels
        where a second smooth random field is in its upper ``septa`` quantile.
    jitter_mm : float
        Random shift (uniform, +-, per axis) of each thigh and of its semi-axes, mm.
    vessels : int
        Number of vessels: straight bright cylinders through the whole slab, each inside
        the muscle of a thigh (alternating sides) and within the field of view.
    vessel_radius_mm : (2,) tuple of float
        Range (uniform) of the vessel radius, mm.
    vessel_signal : (2,) tuple of float
        Range (uniform) of the vessel signal, relative to the fluid.
    vessel_tilt_deg : float
        Largest angle between a vessel and LPS z, degrees (uniform over the cone).

    Notes
    -----
    Tissue fills every part of a voxel that holds no fluid and no distractor or vessel
    (like ``Scenario.background``, to which it adds). Outlines are anti-aliased over one
    pixel (fraction inside = ``clip(1/2 - d / p, 0, 1)``, ``d`` the first-order signed
    distance to the outline, ``p`` the mean pixel size) and evaluated at the voxel centre
    plane: the anatomy is scenery, not ground truth, and is not integrated exactly like
    the tubes. Vessels are integrated exactly (they are cylinders like the tubes).
    """

    gap_mm: float = 50.0
    semi_axes_mm: tuple[float, float] = (62.0, 80.0)
    centre_y_mm: float = 5.0
    muscle_signal: float = 0.4
    fat_signal: float = 0.9
    fat_mm: float = 9.0
    texture: float = 0.2
    texture_mm: float = 1.5
    septa: float = 0.06
    jitter_mm: float = 4.0
    vessels: int = 4
    vessel_radius_mm: tuple[float, float] = (1.2, 3.0)
    vessel_signal: tuple[float, float] = (0.9, 1.3)
    vessel_tilt_deg: float = 15.0


@dataclass(frozen=True)
class EndAir:
    """Air pockets at one end of every tube (leaks, incomplete filling), seed-drawn.

    Each tube, with probability ``probability``, holds an elongated air pocket (a
    capsule, see :class:`Bubble` ``length_mm``) against the wall opposite to gravity,
    its far end touching the end of the tube's fluid at ``end``: ``"top"`` is the end
    with the larger frame z, ``"bottom"`` the one with the smaller (whichever of the
    tube's start and end that is). Straight length uniform in ``length_mm``, radius
    uniform in ``radius_frac`` times the tube radius. Slices through a pocket show the
    fluid as a crescent. Drawn from a stream of the seed of its own (three numbers per
    tube, in the frame's tube order, whatever the probability).
    """

    end: str = "bottom"
    probability: float = 1.0
    length_mm: tuple[float, float] = (3.0, 8.0)
    radius_frac: tuple[float, float] = (0.6, 0.85)


@dataclass(frozen=True)
class AsBuilt:
    """How the physical frame differs from its nominal model (frame mm, degrees).

    The rendered tubes are the as-built ones; the localizer is given the nominal model.
    Applied in this order, in frame coordinates:

    1. **Face spacing**: the frame's extent along frame axis ``i`` (between its
       outermost tube axes, e.g. 60 mm between z001's x = +-30 faces) grows by
       ``face_spacing_mm[i]`` (negative: narrower), a scale about the frame centre;
       plus, per axis, a random error uniform in ``+-random_face_spacing_mm``.
    2. **Per tube**, random: a tilt (rotation vector, each component uniform in
       ``+-random_tilt_deg`` degrees, about the tube's mid-point) and an offset (each
       component uniform in ``+-random_offset_mm``).
    3. **Per tube**, explicit: ``tubes[name] = {"tilt_deg": [rx, ry, rz], "offset_mm":
       [dx, dy, dz]}`` (rotation vector in degrees about the mid-point, then offset).

    Random draws come from ``default_rng([seed, 3])`` with ``seed`` the render seed
    when ``seed`` is null: give a ``seed`` to image *one* physical frame at many poses
    (the render seed then draws the pose and noise only). Draw order: the three face
    spacing errors, then per tube (frame order) three tilts and three offsets.
    """

    tubes: dict = field(default_factory=dict)
    face_spacing_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    random_offset_mm: float = 0.0
    random_tilt_deg: float = 0.0
    random_face_spacing_mm: float = 0.0
    seed: int | None = None


@dataclass(frozen=True)
class GradientWarp:
    """Where the scanner's gradients put the signal of a point: ``x -> x + D(x)``, LPS mm.

    With ``u = x - isocentre_lps`` (mm), ``s = scale`` (relative per-axis gradient
    scale errors), ``g = nonlinearity_mm`` and ``R = radius_mm``::

        D_x = s_x u_x + g_x u_x (u_x^2 + u_y^2 - 4 u_z^2) / R^3
        D_y = s_y u_y + g_y u_y (u_x^2 + u_y^2 - 4 u_z^2) / R^3
        D_z = s_z u_z + g_z u_z (2 u_z^2 - 3 u_x^2 - 3 u_y^2) / (2 R^3)

    A point ``R`` from the isocentre along axis ``i`` moves by ``s_i R + g_i`` along
    ``i``. The cubic terms are the leading third-order (solid harmonic) terms of each
    gradient coil's field, the smooth pincushion / barrel distortion of real gradients;
    the gradient axes are the LPS axes. Intensity is not modulated by the Jacobian
    (``|det J| - 1`` is well below 1 % for realistic values).

    Examples
    --------
    >>> w = GradientWarp(scale=(0.001, 0.0, 0.0), nonlinearity_mm=(0.0, 0.0, 2.0))
    >>> w.displacement([[100.0, 0.0, 0.0], [0.0, 0.0, 200.0]]).round(6).tolist()
    [[0.1, 0.0, 0.0], [0.0, 0.0, 2.0]]
    >>> bool(np.allclose(w.inverse(w.apply([30.0, -40.0, 120.0])), [30.0, -40.0, 120.0]))
    True
    """

    scale: tuple[float, float, float] = (0.0, 0.0, 0.0)
    nonlinearity_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius_mm: float = 200.0
    isocentre_lps: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def is_identity(self) -> bool:
        return not any(self.scale) and not any(self.nonlinearity_mm)

    def displacement(self, points_lps) -> np.ndarray:
        """``D(x)`` (mm, LPS) at points ``(..., 3)`` (LPS mm); float32 input stays float32."""
        pts = np.asarray(points_lps)
        dtype = np.float32 if pts.dtype == np.float32 else np.float64
        u = pts.astype(dtype, copy=False) - np.asarray(self.isocentre_lps, dtype)
        x, y, z = u[..., 0], u[..., 1], u[..., 2]
        s, g, r3 = self.scale, self.nonlinearity_mm, self.radius_mm**3
        q = x * x + y * y
        out = np.empty(np.shape(u), dtype)
        out[..., 0] = s[0] * x + g[0] * x * (q - 4 * z * z) / r3
        out[..., 1] = s[1] * y + g[1] * y * (q - 4 * z * z) / r3
        out[..., 2] = s[2] * z + g[2] * z * (2 * z * z - 3 * q) / (2 * r3)
        return out

    def jacobian(self, points_lps) -> np.ndarray:
        """``d D / d x`` (dimensionless) at points ``(..., 3)``, shape ``(..., 3, 3)``."""
        u = np.asarray(points_lps, float) - np.asarray(self.isocentre_lps, float)
        x, y, z = u[..., 0], u[..., 1], u[..., 2]
        s, g, r3 = self.scale, self.nonlinearity_mm, self.radius_mm**3
        j = np.zeros(np.shape(u) + (3,))
        j[..., 0, 0] = s[0] + g[0] * (3 * x * x + y * y - 4 * z * z) / r3
        j[..., 0, 1] = g[0] * 2 * x * y / r3
        j[..., 0, 2] = g[0] * -8 * x * z / r3
        j[..., 1, 0] = g[1] * 2 * x * y / r3
        j[..., 1, 1] = s[1] + g[1] * (x * x + 3 * y * y - 4 * z * z) / r3
        j[..., 1, 2] = g[1] * -8 * y * z / r3
        j[..., 2, 0] = g[2] * -3 * x * z / r3
        j[..., 2, 1] = g[2] * -3 * y * z / r3
        j[..., 2, 2] = s[2] + g[2] * (6 * z * z - 3 * x * x - 3 * y * y) / (2 * r3)
        return j

    def apply(self, points_lps) -> np.ndarray:
        """Image position (LPS mm) of the signal from physical points ``(..., 3)``."""
        p = np.asarray(points_lps, float)
        return p + self.displacement(p)

    def inverse(self, image_points_lps, iterations: int = 4) -> np.ndarray:
        """Physical points whose signal lands at ``image_points_lps`` (fixed-point
        iteration ``x = y - D(x)``: the error shrinks by ``|dD/dx|`` (< 0.05 for any
        realistic warp) per iteration, from at most ``|D|`` (a few mm))."""
        y = np.asarray(image_points_lps, float)
        x = y - self.displacement(y)
        for _ in range(iterations - 1):
            x = y - self.displacement(x)
        return x

    def plane_crossing(self, a, d, plane_point, normal):
        """Where the image of the line ``a + t d`` (physical LPS mm, unit ``d``) meets a
        plane of the image, by Newton's method on ``t``.

        Returns ``(t, q, e, stretch)``: ``t`` the physical axial position (mm from
        ``a``), ``q`` the image point (LPS mm, on the plane), ``e`` the unit direction of
        the image curve there and ``stretch = |J d|`` (image mm per physical mm along the
        line); ``None`` when the image curve runs parallel to the plane.
        """
        a, d, n = (np.asarray(v, float) for v in (a, d, normal))
        target = float(np.asarray(plane_point, float) @ n)
        dn = float(d @ n)
        if abs(dn) < 1e-9:
            return None
        t = (target - float(a @ n)) / dn
        for _ in range(30):
            x = a + t * d
            slope = float(n @ (d + self.jacobian(x) @ d))
            if abs(slope) < 1e-9:
                return None
            step = (float(self.apply(x) @ n) - target) / slope
            t -= step
            if abs(step) < 1e-11:
                break
        x = a + t * d
        v = d + self.jacobian(x) @ d
        stretch = float(np.linalg.norm(v))
        return t, self.apply(x), v / stretch, stretch


@dataclass(frozen=True)
class Scenario:
    """Every parameter of a synthetic phantom (units: mm, degrees; spaces: frame, LPS).

    Pose: ``frame_to_lps`` (4x4, frame -> LPS) when given; otherwise random: the frame
    +z axis points within ``max_tilt_deg`` of LPS +z (patient superior), uniformly over
    that cone of directions, after an in-plane rotation about frame z drawn uniformly
    from ``inplane_rotation_deg``; the frame centre lands at ``frame_centre_lps`` plus an
    offset drawn uniformly from ``[-offset_mm, +offset_mm]`` per LPS axis.

    Slices: ``orientation`` gives the DICOM row / column directions (or ``row_dir`` and
    ``col_dir`` explicitly), then rotated by ``oblique_deg`` (extrinsic rotations about
    LPS x, y, z, degrees). ``n_slices`` planes, ``slice_thickness_mm`` thick, centres
    ``slice_thickness_mm + slice_gap_mm`` apart along the normal, the middle one through
    the frame centre (plus ``slab_offset_mm`` along the normal). The in-plane image
    centre is ``fov_centre_lps`` (default: ``frame_centre_lps``, i.e. the nominal frame
    centre before the random offset).

    Content: tube radius override, ``missing_tubes``, ``tube_limits_mm`` (name ->
    ``[from, to]`` mm from the tube's start point: the fluid-filled part of a partial
    tube), ``fluid_z_mm`` (``[low, high]`` frame z, mm: every tube holds fluid only
    where its axis is within it, ending in caps perpendicular to the axis; e.g. tubes
    filled over part of their length),
    ``tube_signal`` (name -> fluid signal relative to ``signal``, default 1),
    ``bubbles``, ``end_air`` (:class:`EndAir`: seed-drawn air pockets at one end of
    every tube), ``distractors``, ``anatomy`` (:class:`Anatomy`: thighs, fat, vessels),
    ``gravity_lps`` (default supine: +y = posterior). Imaging: ``signal`` (fluid
    level), ``background`` (tissue level), ``snr`` (``signal`` / noise sigma; ``None``
    = no noise), ``psf_fwhm_mm``, ``coil_shading`` (amplitude, 0..1),
    ``falloff_far`` (receive-coil falloff along the slab: the signal of every voxel
    is multiplied by ``falloff_far ** (j / (n_slices - 1))`` in slice ``j``, 1 in the
    first slice, ``falloff_far`` in the last; noise is not), ``slice_profile``,
    ``profile_edge_mm``. Visibility (truth.json, see :func:`render`):
    ``visible_min_cnr``, ``visible_min_fill``.

    Physical frame and scanner: ``as_built`` (:class:`AsBuilt`: per-tube offsets and
    tilts, face spacing errors; the rendered tubes differ from the nominal model),
    ``gradient_scale``, ``gradient_nonlinearity_mm``, ``gradient_radius_mm`` and
    ``gradient_isocentre_lps`` (default: the centre of the imaged volume) define a
    :class:`GradientWarp` applied to where every signal lands.
    Numerical precision: ``subrows`` sample lines per pixel row, and at most
    ``subplanes`` sub-planes per slab (a tube whose cross-section moves little across
    the slab uses fewer, see ``_tube_subplanes``).
    """

    name: str = "custom"
    description: str = ""
    frame: str = "z001"
    tube_radius_mm: float | None = None
    # pose
    frame_to_lps: tuple | None = None
    max_tilt_deg: float = 10.0
    inplane_rotation_deg: tuple[float, float] = (-15.0, 15.0)
    offset_mm: tuple[float, float, float] = (5.0, 5.0, 3.0)
    frame_centre_lps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # slice geometry
    orientation: str = "axial"
    row_dir: tuple[float, float, float] | None = None
    col_dir: tuple[float, float, float] | None = None
    oblique_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rows: int = 256
    cols: int = 256
    pixel_spacing_mm: tuple[float, float] = (0.5, 0.5)
    slice_thickness_mm: float = 3.0
    slice_gap_mm: float = 0.0
    n_slices: int = 7
    slab_offset_mm: float = 0.0
    fov_centre_lps: tuple[float, float, float] | None = None
    slice_profile: str = "rect"
    profile_edge_mm: float = 0.0
    # imaging
    signal: float = 1000.0
    background: float = 0.0
    snr: float | None = 20.0
    psf_fwhm_mm: float = 0.0
    coil_shading: float = 0.0
    # content
    missing_tubes: tuple[str, ...] = ()
    tube_limits_mm: dict = field(default_factory=dict)
    fluid_z_mm: tuple[float, float] | None = None
    tube_signal: dict = field(default_factory=dict)
    bubbles: tuple[Bubble, ...] = ()
    end_air: EndAir | None = None
    distractors: tuple[Distractor, ...] = ()
    anatomy: Anatomy | None = None
    gravity_lps: tuple[float, float, float] = (0.0, 1.0, 0.0)
    falloff_far: float = 1.0
    # the physical frame and the scanner's gradients
    as_built: AsBuilt | None = None
    gradient_scale: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gradient_nonlinearity_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gradient_radius_mm: float = 200.0
    gradient_isocentre_lps: tuple[float, float, float] | None = None
    # what truth.json calls visible
    visible_min_cnr: float = 3.0
    visible_min_fill: float = 0.5
    # numerical precision
    subrows: int = 16
    subplanes: int = 16

    def replace(self, **changes) -> Scenario:
        """A copy with some parameters changed (validated like :func:`load_scenario`)."""
        data = self.to_dict()
        _check_keys(changes, "override")
        data.update(changes)
        return scenario_from_dict(data, source=self.name)

    def to_dict(self) -> dict:
        """Plain JSON-ready dictionary of every parameter."""
        d = dataclasses.asdict(self)
        d["bubbles"] = [dataclasses.asdict(b) for b in self.bubbles]
        d["distractors"] = [dataclasses.asdict(x) for x in self.distractors]
        for key in ("anatomy", "end_air", "as_built"):
            value = getattr(self, key)
            d[key] = None if value is None else dataclasses.asdict(value)
        return json.loads(json.dumps(d, default=_json_default))


_FIELDS = {f.name for f in dataclasses.fields(Scenario)}


def _check_keys(data: dict, what: str) -> None:
    unknown = sorted(set(data) - _FIELDS)
    if unknown:
        raise InputError(
            f"unknown scenario {what} key {unknown[0]!r}"
            + (f" (and {', '.join(map(repr, unknown[1:]))})" if len(unknown) > 1 else "")
            + f"; known keys: {', '.join(sorted(_FIELDS))}"
        )


def _vec(value, n: int, key: str, source: str) -> tuple[float, ...]:
    try:
        arr = np.asarray(value, float).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"scenario {source}: {key} must be {n} numbers, got {value!r}") from None
    if arr.shape != (n,) or not np.isfinite(arr).all():
        raise InputError(f"scenario {source}: {key} must be {n} finite numbers, got {value!r}")
    return tuple(float(v) for v in arr)


def _num(value, key: str, source: str, *, lo=None, hi=None, lo_open=False) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise InputError(f"scenario {source}: {key} must be a number, got {value!r}") from None
    if (
        not math.isfinite(x)
        or (lo is not None and (x <= lo if lo_open else x < lo))
        or (hi is not None and x > hi)
    ):
        rng = f"{'>' if lo_open else '>='} {lo}" if lo is not None else ""
        if hi is not None:
            rng += f"{' and ' if rng else ''}<= {hi}"
        raise InputError(f"scenario {source}: {key} must be a finite number {rng}, got {value!r}")
    return x


def _int(value, key: str, source: str, lo: int = 1) -> int:
    try:
        x = int(float(value))
        ok = not isinstance(value, bool) and float(value) == x
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise InputError(f"scenario {source}: {key} must be an integer, got {value!r}")
    if x < lo:
        raise InputError(f"scenario {source}: {key} must be >= {lo}, got {value!r}")
    return x


def scenario_from_dict(data: dict, source: str = "<dict>") -> Scenario:
    """Build and validate a :class:`Scenario` from a JSON-style dictionary.

    Raises :class:`~zframe.errors.InputError` naming the key for unknown keys and for
    values of the wrong type or range.
    """
    if not isinstance(data, dict):
        raise InputError(f"scenario {source}: must be a JSON object, got {type(data).__name__}")
    _check_keys(data, f"({source})")
    d = {**dataclasses.asdict(Scenario()), **data}
    s = source
    out: dict[str, Any] = {
        "name": str(d["name"]),
        "description": str(d["description"]),
        "frame": str(d["frame"]),
        "tube_radius_mm": None
        if d["tube_radius_mm"] is None
        else _num(d["tube_radius_mm"], "tube_radius_mm", s, lo=0, lo_open=True),
        "max_tilt_deg": _num(d["max_tilt_deg"], "max_tilt_deg", s, lo=0, hi=90),
        "inplane_rotation_deg": _vec(d["inplane_rotation_deg"], 2, "inplane_rotation_deg", s),
        "offset_mm": _vec(d["offset_mm"], 3, "offset_mm", s),
        "frame_centre_lps": _vec(d["frame_centre_lps"], 3, "frame_centre_lps", s),
        "oblique_deg": _vec(d["oblique_deg"], 3, "oblique_deg", s),
        "rows": _int(d["rows"], "rows", s),
        "cols": _int(d["cols"], "cols", s),
        "pixel_spacing_mm": _vec(d["pixel_spacing_mm"], 2, "pixel_spacing_mm", s),
        "slice_thickness_mm": _num(
            d["slice_thickness_mm"], "slice_thickness_mm", s, lo=0, lo_open=True
        ),
        "n_slices": _int(d["n_slices"], "n_slices", s),
        "slab_offset_mm": _num(d["slab_offset_mm"], "slab_offset_mm", s),
        "profile_edge_mm": _num(d["profile_edge_mm"], "profile_edge_mm", s, lo=0),
        "signal": _num(d["signal"], "signal", s, lo=0, lo_open=True),
        "background": _num(d["background"], "background", s, lo=0),
        "psf_fwhm_mm": _num(d["psf_fwhm_mm"], "psf_fwhm_mm", s, lo=0),
        "coil_shading": _num(d["coil_shading"], "coil_shading", s, lo=0, hi=0.95),
        "gravity_lps": _vec(d["gravity_lps"], 3, "gravity_lps", s),
        "subrows": _int(d["subrows"], "subrows", s),
        "subplanes": _int(d["subplanes"], "subplanes", s),
    }
    if out["inplane_rotation_deg"][0] > out["inplane_rotation_deg"][1]:
        raise InputError(f"scenario {s}: inplane_rotation_deg must be [low, high] with low <= high")
    if min(out["offset_mm"]) < 0:
        raise InputError(f"scenario {s}: offset_mm are half-ranges and must be >= 0")
    if min(out["pixel_spacing_mm"]) <= 0:
        raise InputError(f"scenario {s}: pixel_spacing_mm must be positive (row, col) mm")
    if np.linalg.norm(out["gravity_lps"]) < _EPS:
        raise InputError(f"scenario {s}: gravity_lps must be a non-zero direction")
    out["slice_gap_mm"] = _num(d["slice_gap_mm"], "slice_gap_mm", s)
    if out["slice_gap_mm"] <= -out["slice_thickness_mm"]:
        raise InputError(f"scenario {s}: slice_gap_mm must be > -slice_thickness_mm")
    # orientation
    orient = str(d["orientation"]).lower()
    if orient not in _ORIENTATIONS:
        raise InputError(
            f"scenario {s}: orientation must be one of {', '.join(_ORIENTATIONS)}, got {orient!r}"
        )
    out["orientation"] = orient
    for key in ("row_dir", "col_dir"):
        out[key] = None if d[key] is None else _vec(d[key], 3, key, s)
    if (out["row_dir"] is None) != (out["col_dir"] is None):
        raise InputError(f"scenario {s}: give both row_dir and col_dir, or neither")
    if out["row_dir"] is not None:
        r, c = np.array(out["row_dir"]), np.array(out["col_dir"])
        if min(np.linalg.norm(r), np.linalg.norm(c)) < _EPS or abs(r @ c) > 1e-6 * np.linalg.norm(
            r
        ) * np.linalg.norm(c):
            raise InputError(
                f"scenario {s}: row_dir and col_dir must be non-zero and perpendicular"
            )
    out["fov_centre_lps"] = (
        None if d["fov_centre_lps"] is None else _vec(d["fov_centre_lps"], 3, "fov_centre_lps", s)
    )
    profile = str(d["slice_profile"]).lower()
    if profile not in _PROFILES:
        raise InputError(
            f"scenario {s}: slice_profile must be 'rect' or 'gaussian', got {profile!r}"
        )
    out["slice_profile"] = profile
    snr = d["snr"]
    # No noise: null in JSON, None or +inf in Python, "inf"/"none"/"off" from a CLI --set.
    if isinstance(snr, str) and snr.strip().lower() in ("inf", "none", "off"):
        snr = None
    if isinstance(snr, (int, float)) and not isinstance(snr, bool) and snr == math.inf:
        snr = None
    out["snr"] = None if snr is None else _num(snr, "snr", s, lo=0, lo_open=True)
    # pose
    pose = d["frame_to_lps"]
    if pose is not None:
        try:
            m = np.asarray(pose, float)
            RigidTransform.from_matrix(m)
        except (TypeError, ValueError) as exc:
            raise InputError(
                f"scenario {s}: frame_to_lps is not a rigid 4x4 matrix ({exc})"
            ) from None
        pose = tuple(tuple(float(v) for v in row) for row in m)
    out["frame_to_lps"] = pose
    # content
    out["missing_tubes"] = tuple(str(t) for t in (d["missing_tubes"] or ()))
    limits = d["tube_limits_mm"] or {}
    if not isinstance(limits, dict):
        raise InputError(f"scenario {s}: tube_limits_mm must map tube names to [from, to] mm")
    out["tube_limits_mm"] = {
        str(k): _vec(v, 2, f"tube_limits_mm[{k}]", s) for k, v in limits.items()
    }
    for k, (a, b) in out["tube_limits_mm"].items():
        if not a < b:
            raise InputError(f"scenario {s}: tube_limits_mm[{k}] must be [from, to] with from < to")
    out["bubbles"] = tuple(_bubble(b, i, s) for i, b in enumerate(d["bubbles"] or ()))
    out["distractors"] = tuple(_distractor(x, i, s) for i, x in enumerate(d["distractors"] or ()))
    signals = d["tube_signal"] or {}
    if not isinstance(signals, dict):
        raise InputError(f"scenario {s}: tube_signal must map tube names to relative signals")
    out["tube_signal"] = {
        str(k): _num(v, f"tube_signal[{k}]", s, lo=0, lo_open=True) for k, v in signals.items()
    }
    fz = d["fluid_z_mm"]
    out["fluid_z_mm"] = None if fz is None else _vec(fz, 2, "fluid_z_mm", s)
    if out["fluid_z_mm"] is not None and not out["fluid_z_mm"][0] < out["fluid_z_mm"][1]:
        raise InputError(f"scenario {s}: fluid_z_mm must be [low, high] frame z (mm), low < high")
    out["falloff_far"] = _num(d["falloff_far"], "falloff_far", s, lo=0, lo_open=True)
    out["visible_min_cnr"] = _num(d["visible_min_cnr"], "visible_min_cnr", s, lo=0)
    out["visible_min_fill"] = _num(d["visible_min_fill"], "visible_min_fill", s, lo=0, hi=1)
    out["anatomy"] = _anatomy_params(d["anatomy"], s)
    out["end_air"] = _end_air_params(d["end_air"], s)
    out["as_built"] = _as_built_params(d["as_built"], s)
    out["gradient_scale"] = _vec(d["gradient_scale"], 3, "gradient_scale", s)
    out["gradient_nonlinearity_mm"] = _vec(d["gradient_nonlinearity_mm"], 3, "gradient_nonlinearity_mm", s)
    out["gradient_radius_mm"] = _num(d["gradient_radius_mm"], "gradient_radius_mm", s, lo=0, lo_open=True)
    iso = d["gradient_isocentre_lps"]
    out["gradient_isocentre_lps"] = None if iso is None else _vec(iso, 3, "gradient_isocentre_lps", s)
    if max(abs(v) for v in out["gradient_scale"]) > 0.1:
        raise InputError(f"scenario {s}: gradient_scale are relative errors, each within +-0.1")
    return Scenario(**out)


def _as_built_params(value, source: str) -> AsBuilt | None:
    if value is None:
        return None
    if dataclasses.is_dataclass(value):
        value = dataclasses.asdict(value)
    if not isinstance(value, dict):
        raise InputError(f"scenario {source}: as_built must be an object (or null), got {value!r}")
    known = {f.name for f in dataclasses.fields(AsBuilt)}
    unknown = sorted(set(value) - known)
    if unknown:
        raise InputError(
            f"scenario {source}: as_built has unknown key {unknown[0]!r}; known keys: "
            f"{', '.join(sorted(known))}"
        )
    tubes = value.get("tubes") or {}
    if not isinstance(tubes, dict):
        raise InputError(f"scenario {source}: as_built.tubes must map tube names to deviations")
    out_tubes = {}
    for name, dev in tubes.items():
        where = f"as_built.tubes[{name}]"
        if not isinstance(dev, dict) or set(dev) - {"offset_mm", "tilt_deg"}:
            raise InputError(
                f"scenario {source}: {where} must be an object with 'offset_mm' and/or 'tilt_deg'"
            )
        out_tubes[str(name)] = {k: list(_vec(v, 3, f"{where}.{k}", source)) for k, v in dev.items()}
    seed = value.get("seed")
    out = AsBuilt(
        tubes=out_tubes,
        face_spacing_mm=_vec(value.get("face_spacing_mm", (0, 0, 0)), 3, "as_built.face_spacing_mm", source),
        random_offset_mm=_num(value.get("random_offset_mm", 0), "as_built.random_offset_mm", source, lo=0),
        random_tilt_deg=_num(value.get("random_tilt_deg", 0), "as_built.random_tilt_deg", source, lo=0, hi=10),
        random_face_spacing_mm=_num(value.get("random_face_spacing_mm", 0),
                                    "as_built.random_face_spacing_mm", source, lo=0),
        seed=None if seed is None else _int(seed, "as_built.seed", source, lo=0),
    )
    return out


def _params(cls, value, key: str, source: str) -> dict:
    """A parameter block (``anatomy``, ``end_air``) as checked keyword arguments of
    ``cls``: every key known, each value of its default's type (number, integer, pair
    of numbers or string)."""
    if dataclasses.is_dataclass(value):
        value = dataclasses.asdict(value)
    if not isinstance(value, dict):
        raise InputError(f"scenario {source}: {key} must be an object (or null), got {value!r}")
    defaults = {f.name: f.default for f in dataclasses.fields(cls)}
    unknown = sorted(set(value) - set(defaults))
    if unknown:
        raise InputError(
            f"scenario {source}: {key} has unknown key {unknown[0]!r}; "
            f"known keys: {', '.join(defaults)}"
        )
    out = {}
    for name, v in value.items():
        default, where = defaults[name], f"{key}.{name}"
        if isinstance(default, bool) or isinstance(default, str):
            out[name] = str(v)
        elif isinstance(default, int):
            out[name] = _int(v, where, source, lo=0)
        elif isinstance(default, tuple):
            out[name] = _vec(v, len(default), where, source)
        else:
            out[name] = _num(v, where, source)
    return out


def _range(pair, key: str, source: str, lo: float, hi: float | None = None) -> None:
    a, b = pair
    if not (lo <= a <= b and (hi is None or b <= hi)):
        top = "" if hi is None else f" and <= {hi}"
        raise InputError(f"scenario {source}: {key} must be [low, high] with {lo} <= low <= high{top}")


def _anatomy_params(value, source: str) -> Anatomy | None:
    if value is None:
        return None
    a = Anatomy(**_params(Anatomy, value, "anatomy", source))
    for name in ("gap_mm", "jitter_mm"):
        if getattr(a, name) < 0:
            raise InputError(f"scenario {source}: anatomy.{name} must be >= 0")
    if min(a.semi_axes_mm) <= 0 or not 0 <= a.fat_mm < min(a.semi_axes_mm):
        raise InputError(
            f"scenario {source}: anatomy.semi_axes_mm must be positive and fat_mm in "
            "[0, smallest semi-axis)"
        )
    for name in ("muscle_signal", "fat_signal", "texture", "texture_mm"):
        if getattr(a, name) < 0:
            raise InputError(f"scenario {source}: anatomy.{name} must be >= 0")
    if not 0 <= a.septa <= 1:
        raise InputError(f"scenario {source}: anatomy.septa must be in [0, 1]")
    _range(a.vessel_radius_mm, "anatomy.vessel_radius_mm", source, 0.0)
    if a.vessel_radius_mm[0] <= 0:
        raise InputError(f"scenario {source}: anatomy.vessel_radius_mm must be positive")
    _range(a.vessel_signal, "anatomy.vessel_signal", source, 0.0)
    if not 0 <= a.vessel_tilt_deg <= 80:
        raise InputError(f"scenario {source}: anatomy.vessel_tilt_deg must be in [0, 80]")
    return a


def _end_air_params(value, source: str) -> EndAir | None:
    if value is None:
        return None
    e = EndAir(**_params(EndAir, value, "end_air", source))
    if e.end not in ("top", "bottom"):
        raise InputError(f"scenario {source}: end_air.end must be 'top' or 'bottom', got {e.end!r}")
    if not 0 <= e.probability <= 1:
        raise InputError(f"scenario {source}: end_air.probability must be in [0, 1]")
    _range(e.length_mm, "end_air.length_mm", source, 0.0)
    _range(e.radius_frac, "end_air.radius_frac", source, 0.0, 1.0)
    if e.radius_frac[0] <= 0:
        raise InputError(f"scenario {source}: end_air.radius_frac must be > 0")
    return e


def _item_dict(x, cls, where: str, allowed: set, required: tuple, source: str) -> dict:
    """One list entry of a scenario (a bubble, a distractor) as a checked dict."""
    if isinstance(x, cls):
        x = dataclasses.asdict(x)
    if not isinstance(x, dict):
        raise InputError(f"scenario {source}: {where} must be an object")
    unknown = set(x) - allowed
    if unknown:
        raise InputError(f"scenario {source}: {where} has unknown key {min(unknown)!r}")
    if any(k not in x for k in required):
        raise InputError(f"scenario {source}: {where} needs " + " and ".join(f"'{k}'" for k in required))
    return x


def _bubble(b, i: int, source: str) -> Bubble:
    b = _item_dict(b, Bubble, f"bubbles[{i}]", {"tube", "radius_mm", "at", "at_mm", "length_mm"},
                   ("tube", "radius_mm"), source)
    at, at_mm = b.get("at"), b.get("at_mm")
    if (at is None) == (at_mm is None):
        raise InputError(
            f"scenario {source}: bubbles[{i}] needs exactly one of 'at' (0..1) or 'at_mm'"
        )
    return Bubble(
        str(b["tube"]),
        _num(b["radius_mm"], f"bubbles[{i}].radius_mm", source, lo=0, lo_open=True),
        None if at is None else _num(at, f"bubbles[{i}].at", source, lo=0, hi=1),
        None if at_mm is None else _num(at_mm, f"bubbles[{i}].at_mm", source),
        _num(b.get("length_mm", 0.0), f"bubbles[{i}].length_mm", source, lo=0),
    )


def _distractor(x, i: int, source: str) -> Distractor:
    x = _item_dict(x, Distractor, f"distractors[{i}]", {"centre_mm", "radius_mm", "signal", "space", "end_mm"},
                   ("centre_mm", "radius_mm"), source)
    space = str(x.get("space", "frame")).lower()
    if space not in ("frame", "lps"):
        raise InputError(f"scenario {source}: distractors[{i}].space must be 'frame' or 'lps'")
    centre = _vec(x["centre_mm"], 3, f"distractors[{i}].centre_mm", source)
    end = None
    if x.get("end_mm") is not None:
        end = _vec(x["end_mm"], 3, f"distractors[{i}].end_mm", source)
        if np.linalg.norm(np.subtract(end, centre)) < 1e-6:
            raise InputError(f"scenario {source}: distractors[{i}]: end_mm equals centre_mm (a rod of no length)")
    return Distractor(
        centre,
        _num(x["radius_mm"], f"distractors[{i}].radius_mm", source, lo=0, lo_open=True),
        _num(x.get("signal", 1.0), f"distractors[{i}].signal", source, lo=0),
        space,
        end,
    )


def _scenarios_package():
    return resources.files("zframe._phantoms").joinpath("scenarios")


def available_scenarios() -> list[str]:
    """Names of the scenario files shipped with zframe (``phantoms/scenarios``)."""
    return sorted(p.name[:-5] for p in _scenarios_package().iterdir() if p.name.endswith(".json"))


def load_scenario(name_or_path: str | Path | Scenario = "paper", **overrides) -> Scenario:
    """Load a scenario by shipped name (``"paper"``) or JSON file path, with overrides.

    Parameters
    ----------
    name_or_path : str or path-like or Scenario
        Shipped scenario name, path to a JSON file, or a Scenario to modify.
    **overrides
        Scenario fields to replace (same names and units as the JSON keys).

    Raises
    ------
    InputError
        Unknown scenario name (lists the shipped ones), missing or invalid JSON file,
        unknown keys (named) or invalid values.
    """
    if isinstance(name_or_path, Scenario):
        return name_or_path.replace(**overrides) if overrides else name_or_path
    text = str(name_or_path)
    path = Path(text)
    if path.suffix.lower() == ".json" or path.exists():
        if not path.is_file():
            raise InputError(f"scenario file not found: {path}")
        source, raw = str(path), path.read_text(encoding="utf-8")
    else:
        res = _scenarios_package().joinpath(f"{text}.json")
        if not res.is_file():
            raise InputError(
                f"unknown scenario {text!r}; shipped scenarios: {', '.join(available_scenarios())} "
                "(or give a path to a JSON scenario file)"
            )
        source, raw = text, res.read_text(encoding="utf-8")
    try:
        data = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise InputError(f"scenario {source}: not valid JSON ({exc})") from None
    if isinstance(data, dict):
        data.setdefault("name", path.stem if path.suffix else text)
    _check_keys(overrides, "override")
    return scenario_from_dict({**data, **overrides} if isinstance(data, dict) else data, source)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if dataclasses.is_dataclass(o):
        return dataclasses.asdict(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


# ============================================================================ geometry


@dataclass(frozen=True)
class _SliceGeometry:
    """In-plane grid and slab positions, LPS mm."""

    row_dir: np.ndarray  # LPS direction of growing column index
    col_dir: np.ndarray  # LPS direction of growing row index
    normal: np.ndarray
    origins: np.ndarray  # (K, 3) centre of pixel (0, 0) of each slice
    spacing: tuple[float, float]  # (row spacing, col spacing) mm
    shape: tuple[int, int]  # (rows, cols)


def random_pose(
    scenario: Scenario, frame: FrameModel, rng: np.random.Generator
) -> tuple[RigidTransform, dict]:
    """Draw (or take) the frame -> LPS pose of a scenario.

    Returns the transform and a dict of the realised pose parameters (degrees, mm).
    Draw order is fixed (tilt cosine, tilt azimuth, in-plane angle, offset) so a seed
    always gives the same pose.
    """
    if scenario.frame_to_lps is not None:
        return RigidTransform.from_matrix(np.array(scenario.frame_to_lps)), {"explicit": True}
    # Frame +z uniformly distributed over the cone of half-angle max_tilt around LPS +z.
    cos_max = math.cos(math.radians(scenario.max_tilt_deg))
    cos_t = 1.0 - rng.uniform(0.0, 1.0) * (1.0 - cos_max)
    tilt = math.degrees(math.acos(min(1.0, cos_t)))
    azimuth = rng.uniform(0.0, 360.0)
    lo, hi = scenario.inplane_rotation_deg
    psi = rng.uniform(lo, hi)
    offset = rng.uniform(-1.0, 1.0, 3) * np.asarray(scenario.offset_mm)
    # Tilt = rotation about a horizontal axis perpendicular to the azimuth direction.
    az = math.radians(azimuth)
    axis = np.array([-math.sin(az), math.cos(az), 0.0])
    rot = (
        Rotation.from_rotvec(axis * math.radians(tilt))
        * Rotation.from_euler("z", psi, degrees=True)
    ).as_matrix()
    centre = np.asarray(scenario.frame_centre_lps) + offset
    pose = RigidTransform(rot, centre - rot @ frame.centre)
    return pose, {
        "explicit": False,
        "tilt_deg": tilt,
        "tilt_azimuth_deg": azimuth,
        "inplane_rotation_deg": psi,
        "offset_lps_mm": offset.tolist(),
    }


def slice_geometry(scenario: Scenario, frame_centre_lps) -> _SliceGeometry:
    """Slice planes of a scenario; the slab is centred on ``frame_centre_lps`` (LPS mm)."""
    sc = scenario
    if sc.row_dir is not None:
        row = np.asarray(sc.row_dir, float)
        col = np.asarray(sc.col_dir, float)
    else:
        row, col = (np.asarray(v, float) for v in _ORIENTATIONS[sc.orientation])
    row, col = row / np.linalg.norm(row), col / np.linalg.norm(col)
    obl = Rotation.from_euler("xyz", sc.oblique_deg, degrees=True).as_matrix()
    row, col = obl @ row, obl @ col
    normal = np.cross(row, col)
    normal /= np.linalg.norm(normal)
    fov = np.asarray(
        sc.fov_centre_lps if sc.fov_centre_lps is not None else sc.frame_centre_lps, float
    )
    s_mid = float(np.asarray(frame_centre_lps, float) @ normal) + sc.slab_offset_mm
    mid = fov + (s_mid - fov @ normal) * normal
    step = sc.slice_thickness_mm + sc.slice_gap_mm
    ks = np.arange(sc.n_slices) - (sc.n_slices - 1) / 2.0
    sr, sc_ = sc.pixel_spacing_mm
    corner = -(sc.cols - 1) / 2.0 * sc_ * row - (sc.rows - 1) / 2.0 * sr * col
    origins = mid + ks[:, None] * step * normal + corner
    return _SliceGeometry(row, col, normal, origins, (sr, sc_), (sc.rows, sc.cols))


def profile_samples(scenario: Scenario, n: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Sub-plane offsets (mm along the normal) and weights (sum 1) of the slice profile.

    ``rect``: ``n`` (default ``scenario.subplanes``) mid-points across the thickness,
    equal weights. ``gaussian``: rectangle (thickness) convolved with a Gaussian of FWHM
    ``profile_edge_mm``, sampled at the same spacing over +-(thickness/2 + 3 sigma).
    """
    t = scenario.slice_thickness_mm
    n = scenario.subplanes if n is None else int(n)
    sigma = scenario.profile_edge_mm * _FWHM_TO_SIGMA
    if scenario.slice_profile == "rect" or sigma == 0.0:
        s = -t / 2 + (np.arange(n) + 0.5) * t / n
        return s, np.full(n, 1.0 / n)
    from scipy.special import erf

    half = t / 2 + 3 * sigma
    m = math.ceil(n * 2 * half / t)
    s = -half + (np.arange(m) + 0.5) * 2 * half / m
    w = 0.5 * (
        erf((s + t / 2) / (sigma * math.sqrt(2))) - erf((s - t / 2) / (sigma * math.sqrt(2)))
    )
    return s, w / w.sum()


# ============================================================================ rendering kernel


def _ramp_integral(a, b, alpha, beta):
    """Integral over ``[a, b]`` (where ``b > a``, else 0) of ``clip(alpha + beta * c, 0, 1)``.

    ``alpha`` broadcasts against ``a``; ``beta`` is a scalar. Exact: the clipped ramp's
    antiderivative is piecewise quadratic.
    """
    length = np.maximum(b - a, 0.0)
    if abs(beta) < _EPS:
        return np.clip(alpha, 0.0, 1.0) * length
    b = np.maximum(a, b)

    def g(z):  # antiderivative of clip(z, 0, 1) with g(0) = 0
        return np.where(z <= 0.0, 0.0, np.where(z >= 1.0, z - 0.5, 0.5 * z * z))

    return (g(alpha + beta * b) - g(alpha + beta * a)) / beta


def _cylinder_intervals(p, u, a, d, radius, t0, t1):
    """Column-index interval of each sample line inside a capped cylinder.

    Lines are ``p + c * u`` (``p``: (..., 3) LPS mm at column index 0; ``u``: LPS mm per
    column). The cylinder has axis point ``a``, unit direction ``d``, ``radius`` (mm)
    and is filled between axial positions ``t0 < t1`` (mm from ``a``). Returns
    ``(lo, hi)`` with ``hi <= lo`` for lines that miss.
    """
    w = p - a
    wd = w @ d
    ud = float(u @ d)
    w_perp = w - wd[..., None] * d
    u_perp = u - ud * d
    qa = float(u_perp @ u_perp)
    qb = w_perp @ u_perp
    qc = np.einsum("...i,...i->...", w_perp, w_perp) - radius * radius
    if qa > _EPS:
        disc = qb * qb - qa * qc
        root = np.sqrt(np.maximum(disc, 0.0))
        lo = np.where(disc > 0, (-qb - root) / qa, 0.0)
        hi = np.where(disc > 0, (-qb + root) / qa, 0.0)
    else:  # tube axis along the image rows: each line is inside everywhere or nowhere
        inside = qc < 0
        lo = np.where(inside, -np.inf, 0.0)
        hi = np.where(inside, np.inf, 0.0)
    if abs(ud) > _EPS:
        c0, c1 = (t0 - wd) / ud, (t1 - wd) / ud
        lo = np.maximum(lo, np.minimum(c0, c1))
        hi = np.minimum(hi, np.maximum(c0, c1))
    else:  # lines perpendicular to the axis: inside the caps or not at all
        outside = (wd < t0) | (wd > t1)
        hi = np.where(outside, lo, hi)
    return lo, hi


def _sphere_intervals(p, u, centre, radius):
    """Column-index interval of each line ``p + c * u`` inside a sphere (LPS mm)."""
    w = p - centre
    qa = float(u @ u)
    qb = w @ u
    qc = np.einsum("...i,...i->...", w, w) - radius * radius
    disc = qb * qb - qa * qc
    root = np.sqrt(np.maximum(disc, 0.0))
    lo = np.where(disc > 0, (-qb - root) / qa, 0.0)
    hi = np.where(disc > 0, (-qb + root) / qa, 0.0)
    return lo, hi


def _capsule_intervals(p, u, centre, d, radius, half):
    """Column-index interval of each line ``p + c * u`` inside a capsule (LPS mm): the
    points within ``radius`` of the segment ``centre +- half * d``.

    The capsule is convex, so a line meets it in one interval: the union of the
    intervals of its three parts (two spheres, one capped cylinder), i.e. the smallest
    start and the largest end among the parts the line meets.
    """
    parts = (
        _sphere_intervals(p, u, centre - half * d, radius),
        _sphere_intervals(p, u, centre + half * d, radius),
        _cylinder_intervals(p, u, centre, d, radius, -half, half),
    )
    lo = np.full(np.shape(parts[0][0]), np.inf)
    hi = np.full(np.shape(parts[0][0]), -np.inf)
    for a, b in parts:
        met = b > a
        lo = np.where(met, np.minimum(lo, a), lo)
        hi = np.where(met, np.maximum(hi, b), hi)
    missed = ~(hi > lo)
    return np.where(missed, 0.0, lo), np.where(missed, 0.0, hi)


@dataclass(frozen=True)
class _Solid:
    """One rendered object: a capped cylinder (with bubbles) or a sphere, LPS mm."""

    kind: str  # "tube" | "sphere"
    a: np.ndarray  # axis start (tube) or centre (sphere)
    d: np.ndarray  # unit axis direction (tube)
    radius: float
    t0: float = 0.0
    t1: float = 0.0
    # air inside a tube: (centre, radius, half straight length) capsules along d
    # (half length 0: a sphere)
    voids: tuple[tuple[np.ndarray, float, float], ...] = ()


def _bbox(solid: _Solid, geo: _SliceGeometry, k: int, s_half: float):
    """Pixel box (r0, r1, c0, c1), half-open, holding the solid's footprint in slab k."""
    n = geo.normal
    centre_s = float(geo.origins[k] @ n)
    if solid.kind == "sphere":
        if abs(float(solid.a @ n) - centre_s) > s_half + solid.radius:
            return None
        pts = solid.a[None, :]
    else:
        # A cylinder point is axis(t) + rho * e with |rho| <= R, e perpendicular to the
        # axis, so its distance from the plane differs from axis(t)'s by at most
        # R * sin(angle(axis, normal)): the axis part within `reach` of the centre plane
        # holds every cylinder point inside the slab.
        sa = float(solid.a @ n) - centre_s
        dn = float(solid.d @ n)
        reach = s_half + solid.radius * math.sqrt(max(0.0, 1.0 - dn * dn)) + 1e-6
        t_lo, t_hi = solid.t0 - solid.radius, solid.t1 + solid.radius
        if abs(dn) > _EPS:
            ta, tb = sorted(((-reach - sa) / dn, (reach - sa) / dn))
            t_lo, t_hi = max(t_lo, ta), min(t_hi, tb)
            if t_hi < t_lo:
                return None
        elif abs(sa) > reach:
            return None
        pts = solid.a + np.array([t_lo, t_hi])[:, None] * solid.d
    rel = pts - geo.origins[k]
    sr, sc = geo.spacing
    r = rel @ geo.col_dir / sr
    c = rel @ geo.row_dir / sc
    mr, mc = solid.radius / sr + 2, solid.radius / sc + 2
    r0 = max(0, math.floor(r.min() - mr))
    r1 = min(geo.shape[0], math.ceil(r.max() + mr) + 1)
    c0 = max(0, math.floor(c.min() - mc))
    c1 = min(geo.shape[1], math.ceil(c.max() + mc) + 1)
    if r1 <= r0 or c1 <= c0:
        return None
    return r0, r1, c0, c1


def _line_intervals(solid: _Solid, p, u, normal, s_half_step: float):
    """Fluid intervals (column index) of each sample line ``p + c * u``, shape (J, M).

    Returns ``(pairs, ramp)``: ``pairs[0]`` is the solid's ``(lo, hi)``; for a tube the
    further pairs are its bubbles' intervals within the fluid (to subtract), and
    ``ramp = (wd, ud, delta)`` describes the end caps (see :func:`_strip_overlap`).
    """
    if solid.kind == "sphere":
        return [_sphere_intervals(p, u, solid.a, solid.radius)], None
    d = solid.d
    delta = abs(float(d @ normal)) * s_half_step
    lo, hi = _cylinder_intervals(p, u, solid.a, d, solid.radius, solid.t0 - delta, solid.t1 + delta)
    pairs = [(lo, hi)]
    for centre, rb, half in solid.voids:
        blo, bhi = _sphere_intervals(p, u, centre, rb)
        if half > 0.0:
            blo, bhi = _capsule_intervals(p, u, centre, d, rb, half)
        # Only the part of the bubble that is inside the fluid is subtracted.
        pairs.append((np.maximum(lo, blo), np.minimum(hi, bhi)))
    wd = (p - solid.a) @ d  # axial position (mm) of each line at column 0
    return pairs, (wd, float(u @ d), delta)


def _strip_overlap(solid: _Solid, pairs, ramp, c0: int, c1: int) -> np.ndarray:
    """Fluid length (columns) of each sample line in pixels ``c0 .. c1 - 1``, (J, M, C).

    The cylinder wall is exact along the line. The end caps are integrated exactly over
    each sub-plane's own thickness (``2 * s_half_step`` mm): at a point whose axial
    position is ``t`` on the centre of the sub-plane, the axial positions covered by
    the sub-plane are ``t +- delta`` (``delta = |d . n| * s_half_step``), so the filled
    share is the clipped ramp ``r1 + r0 - 1`` with ``r1 = clip((t1 - t) / 2 delta + 1/2)``
    and ``r0 = clip((t - t0) / 2 delta + 1/2)`` (exact for any ``t1 - t0 > 0``). Without
    it a cap inside the slab would be quantised to ``thickness / subplanes``.
    """
    edges = np.arange(c0, c1, dtype=float)
    caps_inside = False
    if ramp is not None:
        wd, ud, delta = ramp
        # Axial positions met in these pixels; when both caps are beyond them (slices
        # through the frame middle) the ramps are all 1 and can be skipped.
        t_min = float(wd.min()) + min(ud * (c0 - 0.5), ud * (c1 - 0.5))
        t_max = float(wd.max()) + max(ud * (c0 - 0.5), ud * (c1 - 0.5))
        caps_inside = delta > 1e-9 and (t_min - delta < solid.t0 or t_max + delta > solid.t1)
        # (delta == 0: tube parallel to the slice plane, caps are hard clips along the line)
    ov = None
    for n_pair, (a_, b_) in enumerate(pairs):
        a = np.maximum(a_[..., None], edges - 0.5)
        b = np.minimum(b_[..., None], edges + 0.5)
        if caps_inside:
            k2 = 1.0 / (2.0 * delta)
            w = wd[..., None]
            part = (
                _ramp_integral(a, b, (solid.t1 - w) * k2 + 0.5, -ud * k2)
                + _ramp_integral(a, b, (w - solid.t0) * k2 + 0.5, ud * k2)
                - np.maximum(b - a, 0.0)
            )
        else:
            part = np.maximum(b - a, 0.0)
        ov = part if n_pair == 0 else ov - part
    return ov


def _warped_solid(solid: _Solid, warp: GradientWarp, geo: _SliceGeometry, k: int) -> _Solid:
    """The solid as the gradients image it near slice ``k``'s centre plane.

    A sphere moves to the image of its centre. A tube is replaced by the tangent of its
    image curve where that curve crosses the centre plane (:meth:`GradientWarp.
    plane_crossing`): a straight tube through the exact image crossing, along the image
    direction there, with axial positions stretched by ``|J d|``; its voids move with
    it. Exact to first order in the slab: the image curve's bending over the few mm of
    a slab and the strain of the cross-section (both of order ``|dD/dx|``, < 1 %) are
    not rendered. A tube along the plane is linearised at the middle of its fluid.
    """
    if solid.kind == "sphere":
        return dataclasses.replace(solid, a=warp.apply(solid.a))
    hit = warp.plane_crossing(solid.a, solid.d, geo.origins[k], geo.normal)
    if hit is None:
        t = 0.5 * (solid.t0 + solid.t1)
        x = solid.a + t * solid.d
        v = solid.d + warp.jacobian(x) @ solid.d
        stretch = float(np.linalg.norm(v))
        q, e = warp.apply(x), v / stretch
    else:
        t, q, e, stretch = hit
    voids = tuple((warp.apply(c), rb, half * stretch) for c, rb, half in solid.voids)
    return _Solid("tube", q - t * stretch * e, e, solid.radius, solid.t0 * stretch,
                  solid.t1 * stretch, voids)


def _voids_near(solid: _Solid, geo: _SliceGeometry, k: int, s_half: float) -> _Solid:
    """The solid with only the voids that reach slab ``k`` (``s_half``: the profile's
    half-extent, mm): the others meet none of its sample lines, so leaving them out
    changes nothing but the time."""
    if not solid.voids:
        return solid
    n = geo.normal
    centre_s = float(geo.origins[k] @ n)
    dn = abs(float(solid.d @ n))
    near = tuple(
        v for v in solid.voids
        if abs(float(v[0] @ n) - centre_s) <= s_half + v[1] + v[2] * dn + 1e-6
    )
    return solid if len(near) == len(solid.voids) else dataclasses.replace(solid, voids=near)


def _tube_subplanes(solid: _Solid, geo: _SliceGeometry, sc: Scenario, s_half: float) -> int:
    """Sub-planes a tube needs: its cross-section must move <= 0.2 px between two.

    The in-plane shift of a tube's cross-section across the slab is
    ``2 * s_half * tan(angle between axis and normal)``. The centroid and the integral
    are exact for any count (the sub-planes are symmetric about the centre plane); the
    count only sets how well each voxel's share is resolved (measured in
    ``benchmarks/bench_phantom.py``). Tubes with bubbles always get ``sc.subplanes``:
    a sphere's cross-section changes with depth even when the tube's does not.
    """
    if solid.voids:
        return sc.subplanes
    dn = abs(float(solid.d @ geo.normal))
    if dn < 1e-6:
        return sc.subplanes
    shift_px = 2 * s_half * math.sqrt(max(0.0, 1 - dn * dn)) / dn / min(geo.spacing)
    return int(min(sc.subplanes, max(2, math.ceil(shift_px / 0.2))))


def _render_solid(
    solid: _Solid, geo: _SliceGeometry, k: int, s_off, s_w, subrows: int, box, s_half_step: float
):
    """Volume fraction of the solid in each pixel of ``box`` (rows x cols) of slice k.

    The box is processed in strips of pixel rows, each over only the columns its sample
    lines actually meet, so that a long tube lying across the image (e.g. in a sagittal
    slice) costs its footprint, not its bounding rectangle.
    """
    r0, r1, c0, c1 = box
    sr, sc = geo.spacing
    y = r0 - 0.5 + (np.arange((r1 - r0) * subrows) + 0.5) / subrows  # sub-row centres
    p = (
        geo.origins[k] + s_off[:, None, None] * geo.normal + (y * sr)[None, :, None] * geo.col_dir
    )  # (J, M, 3) LPS at column index 0
    u = geo.row_dir * sc
    pairs, ramp = _line_intervals(solid, p, u, geo.normal, s_half_step)
    lo, hi = pairs[0]
    out = np.zeros((r1 - r0, c1 - c0))
    strip = r1 - r0 if c1 - c0 <= 40 else 8  # pixel rows per strip
    for rs in range(0, r1 - r0, strip):
        re = min(rs + strip, r1 - r0)
        m = slice(rs * subrows, re * subrows)
        lo_s, hi_s = lo[:, m], hi[:, m]
        hit = hi_s > lo_s
        if not hit.any():
            continue
        # Pixels met: the one holding lo (index round(lo)) to the one holding hi.
        cmin = max(c0, math.floor(max(float(lo_s[hit].min()), c0 - 1.0) + 0.5))
        cmax = min(c1, math.floor(min(float(hi_s[hit].max()), c1 + 1.0) + 0.5) + 1)
        if cmax <= cmin:
            continue
        sub_pairs = [(a[:, m], b[:, m]) for a, b in pairs]
        sub_ramp = None if ramp is None else (ramp[0][:, m], ramp[1], ramp[2])
        ov = _strip_overlap(solid, sub_pairs, sub_ramp, cmin, cmax)
        j, _, nc = ov.shape
        frac = (s_w @ ov.reshape(j, -1)).reshape(re - rs, subrows, nc).sum(axis=1) / subrows
        out[rs:re, cmin - c0 : cmax - c0] = frac
    return np.clip(out, 0.0, 1.0)


# ============================================================================ phantom


@dataclass(frozen=True, eq=False)
class Phantom:
    """A rendered phantom.

    Attributes
    ----------
    volume : Volume
        The image (float32, arbitrary signal units), with exact LPS geometry.
    frame_to_lps : RigidTransform
        True pose, frame -> LPS (mm).
    frame : FrameModel
        The nominal frame model (with the scenario's radius override, if any): the one a
        localizer is given.
    scenario : Scenario
        Every parameter used.
    seed : int
        Random seed.
    truth : dict
        JSON-ready ground truth (exactly what :func:`write_phantom` puts in truth.json).
    built_frame : FrameModel
        The tubes actually rendered, in frame coordinates: the as-built frame
        (:class:`AsBuilt`), ``frame`` itself without one.
    """

    volume: Volume
    frame_to_lps: RigidTransform
    frame: FrameModel
    scenario: Scenario
    seed: int
    truth: dict
    built_frame: FrameModel | None = None

    def __post_init__(self) -> None:
        if self.built_frame is None:
            object.__setattr__(self, "built_frame", self.frame)

    def crossings(self) -> tuple[np.ndarray, np.ndarray]:
        """Truth crossings as arrays: LPS ``(K, n_tubes, 3)`` mm and pixel ``(K, n_tubes, 2)``
        ``(r, c)``; NaN where the truth is null (tube absent, beyond its ends, outside the
        image)."""
        rows = self.truth["crossings"]
        lps = np.full((len(rows), len(self.frame.tubes), 3), np.nan)
        rc = np.full((len(rows), len(self.frame.tubes), 2), np.nan)
        for k, row in enumerate(rows):
            for i, t in enumerate(row["tubes"]):
                if t["lps"] is not None:
                    lps[k, i] = t["lps"]
                    rc[k, i] = t["pixel_rc"]
        return lps, rc


def as_built_frame(frame: FrameModel, as_built: AsBuilt | None, seed: int = 0) -> tuple[FrameModel, dict]:
    """The physical frame: ``frame`` (nominal) with the deviations of ``as_built``.

    Parameters
    ----------
    frame : FrameModel
        Nominal model (frame coordinates, mm).
    as_built : AsBuilt or None
        Deviations (see :class:`AsBuilt`); None: the nominal frame itself.
    seed : int
        Render seed, used for the random deviations when ``as_built.seed`` is null.

    Returns
    -------
    (FrameModel, dict)
        The as-built model (same tube names, kinds and radii; frame coordinates, mm)
        and a JSON-ready record: the seed used, the total face spacing errors, per tube
        the nominal and as-built end points, the mid-point offset (mm) and the angle
        (degrees) between the nominal and the as-built axis, and the best rigid
        alignment of the as-built end points onto the nominal ones (``rigid_fit``:
        4x4 as-built -> nominal, and its RMS, mm).
    """
    if as_built is None:
        return frame, {}
    names = frame.tube_names
    unknown = sorted(set(as_built.tubes) - set(names))
    if unknown:
        raise InputError(f"as_built.tubes names unknown tube {unknown[0]!r} (frame {frame.name}: {', '.join(names)})")
    used_seed = int(seed if as_built.seed is None else as_built.seed)
    rng = np.random.default_rng([used_seed, _STREAM_AS_BUILT])
    pts = np.vstack([frame.starts, frame.ends])
    lo, hi = pts.min(0), pts.max(0)
    extent = hi - lo
    spacing = np.asarray(as_built.face_spacing_mm, float) + rng.uniform(-1, 1, 3) * as_built.random_face_spacing_mm
    for i in range(3):
        if abs(spacing[i]) > 0 and extent[i] < 1e-9:
            raise InputError(f"as_built.face_spacing_mm[{i}]: the frame has no extent along axis {i}")
    scale = 1.0 + np.divide(spacing, extent, out=np.zeros(3), where=extent > 1e-9)
    centre = (lo + hi) / 2
    tubes, records = [], []
    for tube in frame.tubes:
        tilt = rng.uniform(-1, 1, 3) * as_built.random_tilt_deg
        offset = rng.uniform(-1, 1, 3) * as_built.random_offset_mm
        a = centre + (np.asarray(tube.start, float) - centre) * scale
        b = centre + (np.asarray(tube.end, float) - centre) * scale
        mid = (a + b) / 2
        rot = Rotation.from_rotvec(np.radians(tilt))
        a, b = mid + rot.apply(a - mid) + offset, mid + rot.apply(b - mid) + offset
        dev = as_built.tubes.get(tube.name, {})
        mid = (a + b) / 2
        rot = Rotation.from_rotvec(np.radians(dev.get("tilt_deg", (0.0, 0.0, 0.0))))
        shift = np.asarray(dev.get("offset_mm", (0.0, 0.0, 0.0)), float)
        a, b = mid + rot.apply(a - mid) + shift, mid + rot.apply(b - mid) + shift
        kind = "parallel" if tube.is_parallel else "diagonal"
        tubes.append(Tube(tube.name, a, b, tube.radius_mm, kind))
        cos = float(np.clip((b - a) @ tube.direction / np.linalg.norm(b - a), -1, 1))
        records.append({
            "name": tube.name,
            "nominal_start_mm": np.asarray(tube.start, float).tolist(),
            "nominal_end_mm": np.asarray(tube.end, float).tolist(),
            "start_mm": a.tolist(),
            "end_mm": b.tolist(),
            "mid_offset_mm": ((a + b) / 2 - (np.asarray(tube.start) + np.asarray(tube.end)) / 2).tolist(),
            "angle_deg": math.degrees(math.acos(cos)),
        })
    built = FrameModel(frame.name, tuple(tubes), frame.description, metadata=frame.metadata)
    from .registration import register_points

    fit = register_points(np.vstack([built.starts, built.ends]), pts)
    return built, {
        "seed": used_seed,
        "face_spacing_mm": spacing.tolist(),
        "tubes": records,
        "rigid_fit": {"as_built_to_nominal": fit.transform.matrix.tolist(), "rms_mm": float(fit.fre_mm)},
    }


def _frame_with_radius(frame: FrameModel, radius: float | None) -> FrameModel:
    if radius is None:
        return frame
    tubes = tuple(Tube(t.name, t.start, t.end, float(radius), t.kind) for t in frame.tubes)
    return FrameModel(frame.name, tubes, frame.description, metadata=frame.metadata)


def _check_content(sc: Scenario, frame: FrameModel) -> None:
    names = set(frame.tube_names)
    where = f"scenario {sc.name}"
    for t in sc.missing_tubes:
        if t not in names:
            raise InputError(
                f"{where}: missing_tubes names unknown tube {t!r} "
                f"(frame {frame.name}: {', '.join(frame.tube_names)})"
            )
    for key in ("tube_limits_mm", "tube_signal"):
        for t in getattr(sc, key):
            if t not in names:
                raise InputError(f"{where}: {key} names unknown tube {t!r}")
    _check_bubbles(sc.bubbles, frame, where, "bubbles")


def _check_bubbles(bubbles, frame: FrameModel, where: str, what: str) -> None:
    """Bubbles name real tubes, fit inside them and do not overlap one another."""
    by_name = {t.name: t for t in frame.tubes}
    placed: dict[str, list[tuple[float, float]]] = {}
    for i, b in enumerate(bubbles):
        if b.tube not in by_name:
            raise InputError(f"{where}: {what}[{i}] names unknown tube {b.tube!r}")
        tube = by_name[b.tube]
        if b.radius_mm > tube.radius_mm:
            raise InputError(
                f"{where}: {what}[{i}] radius {b.radius_mm} mm exceeds the tube radius "
                f"{tube.radius_mm} mm"
            )
        at = _bubble_at_mm(b, tube)
        reach = b.radius_mm + b.length_mm / 2  # half its extent along the axis
        for other_at, other_reach in placed.get(b.tube, []):
            if abs(at - other_at) < reach + other_reach:
                raise InputError(f"{where}: {what}[{i}] overlaps another bubble in {b.tube}")
        placed.setdefault(b.tube, []).append((at, reach))


def _bubble_at_mm(b: Bubble, tube: Tube) -> float:
    return b.at_mm if b.at_mm is not None else b.at * tube.length_mm


def _fluid_range(sc: Scenario, tube: Tube) -> tuple[float, float]:
    """Axial range (mm from the tube's start point) that holds fluid: ``tube_limits_mm``
    (default the whole tube), cut to where the axis has frame z within ``fluid_z_mm``."""
    t0, t1 = (float(v) for v in sc.tube_limits_mm.get(tube.name, (0.0, tube.length_mm)))
    if sc.fluid_z_mm is not None:
        lo, hi = sc.fluid_z_mm
        z0, dz = float(tube.start[2]), float(tube.direction[2])
        if abs(dz) > 1e-12:  # z(t) = z0 + t dz, in either direction
            ta, tb = sorted(((lo - z0) / dz, (hi - z0) / dz))
            t0, t1 = max(t0, ta), min(t1, tb)
        elif not lo <= z0 <= hi:
            t1 = t0
    if not t1 > t0:
        raise InputError(
            f"scenario {sc.name}: tube {tube.name} holds no fluid (tube_limits_mm / "
            "fluid_z_mm); list it in missing_tubes instead"
        )
    return t0, t1


def _end_air_bubbles(sc: Scenario, frame: FrameModel, seed: int) -> tuple[Bubble, ...]:
    """The air pockets of ``sc.end_air``, drawn from the seed's end-air stream."""
    ea = sc.end_air
    if ea is None:
        return ()
    rng = np.random.default_rng([seed, _STREAM_END_AIR])
    out = []
    for tube in frame.tubes:
        u_have, u_len, u_rad = rng.uniform(0.0, 1.0, 3)  # always three draws per tube
        if tube.name in sc.missing_tubes or u_have >= ea.probability:
            continue
        length = ea.length_mm[0] + u_len * (ea.length_mm[1] - ea.length_mm[0])
        radius = tube.radius_mm * (ea.radius_frac[0] + u_rad * (ea.radius_frac[1] - ea.radius_frac[0]))
        t0, t1 = _fluid_range(sc, tube)
        top_is_end = tube.end[2] >= tube.start[2]  # axial position grows toward the end point
        at_far = (ea.end == "top") == top_is_end  # the pocket sits at the fluid's far end
        reach = radius + length / 2
        at = t1 - reach if at_far else t0 + reach
        out.append(Bubble(tube.name, float(radius), at_mm=float(at), length_mm=float(length)))
    return tuple(out)


def _solids(sc: Scenario, frame: FrameModel, pose: RigidTransform, gravity: np.ndarray, bubbles):
    """LPS solids of the frame's present tubes, and the distractors; plus truth records."""
    tubes: list[_Solid | None] = []
    bubbles_truth = []
    for tube in frame.tubes:
        if tube.name in sc.missing_tubes:
            tubes.append(None)
            continue
        a = pose.apply(tube.start)
        d = pose.apply_vector(tube.direction)
        t0, t1 = _fluid_range(sc, tube)
        voids = []
        for b in bubbles:
            if b.tube != tube.name:
                continue
            at = _bubble_at_mm(b, tube)
            up = -gravity - (-gravity @ d) * d  # "up" perpendicular to the tube
            norm = np.linalg.norm(up)
            up = up / norm if norm > 1e-6 else np.zeros(3)
            centre = a + at * d + (tube.radius_mm - b.radius_mm) * up
            voids.append((centre, b.radius_mm, b.length_mm / 2))
            bubbles_truth.append(
                {
                    "tube": tube.name,
                    "at_mm": at,
                    "radius_mm": b.radius_mm,
                    "length_mm": b.length_mm,
                    "centre_lps": centre.tolist(),
                }
            )
        tubes.append(_Solid("tube", a, d, tube.radius_mm, float(t0), float(t1), tuple(voids)))
    spheres = []
    for x in sc.distractors:
        c = np.asarray(x.centre_mm, float)
        c = pose.apply(c) if x.space == "frame" else c
        if x.end_mm is None:
            spheres.append((_Solid("sphere", c, np.zeros(3), x.radius_mm), x.signal))
            continue
        e = np.asarray(x.end_mm, float)
        e = pose.apply(e) if x.space == "frame" else e
        length = float(np.linalg.norm(e - c))
        spheres.append((_Solid("tube", c, (e - c) / length, x.radius_mm, 0.0, length), x.signal))
    return tubes, spheres, bubbles_truth


def _crossing_truth(
    frame, tubes, sc: Scenario, pose: RigidTransform, geo: _SliceGeometry, vol: Volume, tube_mm3,
    warp: GradientWarp | None = None,
):
    """Per slice and tube: where the axis crosses the slice's centre plane (LPS mm and
    pixel ``(r, c)``), or null with the reason; ``fill`` is the tube's fluid volume in
    the slab over that of a complete, bubble-free crossing (1 = whole cross-section).

    ``frame`` is the geometry rendered (the as-built frame). With a gradient ``warp``
    the crossing is where the *image* of the axis meets the plane (where its signal
    lands), ``source_lps`` the physical axis point imaged there and ``axial_mm`` its
    position along the physical tube."""
    out = []
    for k in range(len(geo.origins)):
        rows = []
        for i, tube in enumerate(frame.tubes):
            rec = {"tube": tube.name, "lps": None, "pixel_rc": None, "axial_mm": None, "fill": 0.0}
            solid = tubes[i]
            a = pose.apply(tube.start)
            d = pose.apply_vector(tube.direction)
            hit = None
            if warp is not None:
                hit = warp.plane_crossing(a, d, geo.origins[k], geo.normal)
                dn = 0.0 if hit is None else float(hit[2] @ geo.normal)
            else:
                dn = float(d @ geo.normal)
            if abs(dn) > _EPS:
                full = math.pi * tube.radius_mm**2 * sc.slice_thickness_mm / abs(dn)
                rec["fill"] = float(tube_mm3[k, i] / full)
            if solid is None:
                rec["status"] = "missing"
            elif abs(dn) < _EPS:
                rec["status"] = "parallel_to_plane"
            else:
                if hit is None:
                    t = float((geo.origins[k] - a) @ geo.normal) / dn
                    p = a + t * d
                else:
                    t, p = hit[0], hit[1]
                    rec["source_lps"] = (a + t * d).tolist()
                rc = vol.lps_to_pixel(k, p)
                rec["axial_mm"] = t
                if not (solid.t0 <= t <= solid.t1):
                    rec["status"] = "beyond_tube_end"
                elif not (-0.5 <= rc[0] <= sc.rows - 0.5 and -0.5 <= rc[1] <= sc.cols - 0.5):
                    rec["status"] = "outside_image"
                else:
                    rec.update(status="ok", lps=p.tolist(), pixel_rc=rc.tolist())
            rows.append(rec)
        out.append({"slice": k, "centre_lps": (geo.origins[k] + 0).tolist(), "tubes": rows})
    return out


def _shading(
    sc: Scenario, geo: _SliceGeometry, fov_centre: np.ndarray, g: np.ndarray
) -> np.ndarray:
    """Smooth multiplicative coil sensitivity at every voxel centre, (K, rows, cols).

    ``1 + a * tanh(d / L)``: ``d`` the signed distance (mm) of the voxel centre from
    ``fov_centre`` (LPS) along the unit direction ``g``, ``L`` half the in-plane field of
    view diagonal (mm), ``a = sc.coil_shading``.
    """
    sr, sc_ = geo.spacing
    half_diag = 0.5 * math.hypot(sc.rows * sr, sc.cols * sc_)
    base = (geo.origins - fov_centre) @ g  # (K,)
    dr = sr * float(geo.col_dir @ g)
    dc = sc_ * float(geo.row_dir @ g)
    dist = (
        base[:, None, None]
        + dr * np.arange(sc.rows)[None, :, None]
        + dc * np.arange(sc.cols)[None, None, :]
    )
    return (1.0 + sc.coil_shading * np.tanh(dist / half_diag)).astype(np.float32)


def _gradient_warp(sc: Scenario, geo: _SliceGeometry) -> GradientWarp | None:
    """The scenario's :class:`GradientWarp` (None when it moves nothing); the isocentre
    defaults to the centre of the imaged volume (LPS mm)."""
    if not any(sc.gradient_scale) and not any(sc.gradient_nonlinearity_mm):
        return None
    iso = sc.gradient_isocentre_lps
    if iso is None:
        sr, sc_ = geo.spacing
        rows, cols = geo.shape
        centres = geo.origins + (cols - 1) / 2 * sc_ * geo.row_dir + (rows - 1) / 2 * sr * geo.col_dir
        iso = tuple(float(v) for v in centres.mean(axis=0))
    return GradientWarp(sc.gradient_scale, sc.gradient_nonlinearity_mm, sc.gradient_radius_mm, iso)


def _voxel_centres(geo: _SliceGeometry, axes=(0, 1, 2)) -> np.ndarray:
    """LPS coordinates ``axes`` (0 = x, 1 = y, 2 = z; mm) of every voxel centre,
    (K, rows, cols, len(axes)), float32."""
    rows, cols = geo.shape
    sr, sc = geo.spacing
    ax = list(axes)
    o = geo.origins[:, ax].astype(np.float32)
    dr = (geo.col_dir[ax] * sr).astype(np.float32)
    dc = (geo.row_dir[ax] * sc).astype(np.float32)
    return (
        o[:, None, None, :]
        + np.arange(rows, dtype=np.float32)[None, :, None, None] * dr
        + np.arange(cols, dtype=np.float32)[None, None, :, None] * dc
    )


def _smooth_field(rng, shape, sigma_mm, spacing_mm) -> np.ndarray:
    """Gaussian random field on the voxel grid: white noise smoothed by a Gaussian of
    ``sigma_mm`` (per-axis voxel sizes ``spacing_mm``), scaled to unit standard
    deviation."""
    f = rng.standard_normal(shape, dtype=np.float32)
    sigma = [sigma_mm / max(h, _EPS) if n > 1 else 0.0 for n, h in zip(shape, spacing_mm)]
    f = gaussian_filter(f, sigma, mode="reflect", truncate=3.0)
    sd = float(f.std())
    return f / sd if sd > 0 else f


def _inside_fraction(u, v, a, b, pixel_mm):
    """Anti-aliased share of each voxel inside the ellipse ``(u/a)^2 + (v/b)^2 <= 1``
    (``u, v`` mm from its centre): ``clip(1/2 - d / pixel_mm, 0, 1)`` with ``d`` the
    first-order signed distance (mm) to the outline."""
    rho = np.sqrt((u / a) ** 2 + (v / b) ** 2)
    grad = np.sqrt((u / (a * a)) ** 2 + (v / (b * b)) ** 2) / np.maximum(rho, 1e-6)
    dist = (rho - 1.0) / np.maximum(grad, 1e-9)
    return np.clip(0.5 - dist / pixel_mm, 0.0, 1.0)


def _anatomy_tissue(an: Anatomy, geo: _SliceGeometry, fov_centre, points, rng):
    """Tissue signal (relative to the fluid) at every voxel, the vessel solids and the
    truth record of :class:`Anatomy` ``an``.

    ``points``: (K, rows, cols, 2+) LPS x, y (mm) where each voxel's tissue is looked up. Draw
    order: per thigh (LPS -x side, then +x) four jitters; then per thigh its texture
    and septa fields (on the pixel box holding it); then the vessels.
    """
    shape = points.shape[:3]
    px = float(np.mean(geo.spacing))
    step = float(np.linalg.norm(geo.origins[1] - geo.origins[0])) if shape[0] > 1 else 1.0
    voxel = (step, geo.spacing[0], geo.spacing[1])
    thighs = []
    for side in (-1.0, 1.0):
        j = rng.uniform(-1.0, 1.0, 4)
        a = an.semi_axes_mm[0] + j[2] * an.jitter_mm
        b = an.semi_axes_mm[1] + j[3] * an.jitter_mm
        # medial edge gap_mm .. gap_mm + jitter_mm from the field-of-view centre
        cx = fov_centre[0] + side * (an.gap_mm + 0.5 * (j[0] + 1.0) * an.jitter_mm + a)
        cy = fov_centre[1] + an.centre_y_mm + j[1] * an.jitter_mm
        thighs.append((side, cx, cy, a, b))
    from scipy.special import ndtri

    # fat septa: thin sheets around the zero level of a smooth field, about `septa` of
    # the muscle (|field| < w holds that share of a unit normal variable)
    w = float(ndtri(0.5 + 0.5 * an.septa)) if an.septa > 0 else 0.0
    tissue = np.zeros(shape, np.float32)
    x, y = points[..., 0], points[..., 1]  # LPS x, y (mm)
    for _, cx, cy, a, b in thighs:
        u, v = x - np.float32(cx), y - np.float32(cy)
        # the pixel box (all slices) that holds this thigh
        near = (u / (a + 2 * px)) ** 2 + (v / (b + 2 * px)) ** 2 <= 1.0
        rows_in, cols_in = np.flatnonzero(near.any(axis=(0, 2))), np.flatnonzero(near.any(axis=(0, 1)))
        if rows_in.size == 0:
            continue
        box = (slice(None), slice(rows_in[0], rows_in[-1] + 1), slice(cols_in[0], cols_in[-1] + 1))
        u, v = u[box], v[box]
        texture = _smooth_field(rng, u.shape, an.texture_mm, voxel)
        muscle = an.muscle_signal * np.maximum(1.0 + an.texture * texture, 0.0)
        if w > 0:
            septa_field = _smooth_field(rng, u.shape, 6.0 * an.texture_mm, voxel)
            septa = np.clip((w - np.abs(septa_field)) / w + 0.5, 0.0, 1.0)
            muscle = muscle * (1.0 - septa) + an.fat_signal * septa
        outer = _inside_fraction(u, v, a, b, px)
        core = _inside_fraction(u, v, a - an.fat_mm, b - an.fat_mm, px)
        tissue[box] += an.fat_signal * (outer - core) + muscle * core
    vessels, vessels_truth = [], []
    sr, sc = geo.spacing
    rows, cols = geo.shape
    mid = geo.origins[len(geo.origins) // 2]
    normal = geo.normal
    for n in range(an.vessels):
        side, cx, cy, a, b = thighs[n % 2]
        radius = float(rng.uniform(*an.vessel_radius_mm))
        signal = float(rng.uniform(*an.vessel_signal))
        cos_t = 1.0 - rng.uniform() * (1.0 - math.cos(math.radians(an.vessel_tilt_deg)))
        az = rng.uniform(0.0, 2.0 * math.pi)
        sin_t = math.sqrt(max(0.0, 1.0 - cos_t * cos_t))
        d = np.array([sin_t * math.cos(az), sin_t * math.sin(az), cos_t])
        for _ in range(200):  # a point in the muscle, inside the field of view
            rho, phi = math.sqrt(rng.uniform(0.0, 0.8**2)), rng.uniform(0.0, 2.0 * math.pi)
            q = np.array([cx + rho * (a - an.fat_mm) * math.cos(phi),
                          cy + rho * (b - an.fat_mm) * math.sin(phi), 0.0])
            # where the vessel meets the slab's middle plane
            dn = float(d @ normal)
            q[2] = fov_centre[2]
            if abs(dn) > 1e-6:
                q = q + float((mid - q) @ normal) / dn * d
            rel = q - mid
            r, c = rel @ geo.col_dir / sr, rel @ geo.row_dir / sc
            m_r, m_c = radius / sr + 2, radius / sc + 2
            if m_r <= r <= rows - 1 - m_r and m_c <= c <= cols - 1 - m_c:
                break
        else:
            continue  # no room for it in this field of view
        half = 1000.0
        vessels.append((_Solid("tube", q - half * d, d, radius, 0.0, 2 * half), signal))
        vessels_truth.append(
            {"point_lps": q.tolist(), "direction_lps": d.tolist(), "radius_mm": radius, "signal": signal}
        )
    truth = {
        "thighs": [
            {"centre_lps": [cx, cy, float(fov_centre[2])], "axis_lps": [0.0, 0.0, 1.0],
             "semi_axes_mm": [a, b], "fat_mm": an.fat_mm}
            for _, cx, cy, a, b in thighs
        ],
        "vessels": vessels_truth,
    }
    return tissue, vessels, truth


def _visibility(sc: Scenario, frame, crossings, peak, contrast, modulation, noise_sigma, geo) -> None:
    """Mark in ``crossings`` (in place) the tube crossings a reader can see.

    A crossing is **visible** when (1) the tube axis crosses the slice's centre plane
    inside its fluid and the whole cross-section (the crossing +- the tube radius)
    is inside the image, (2) the slab holds at least ``visible_min_fill`` of a full
    crossing's fluid (``fill``; bubbles and tube ends count), and (3) its expected
    contrast-to-noise ratio ``cnr`` is at least ``visible_min_cnr`` (any, without
    noise). ``cnr = contrast / sigma``: ``contrast`` the largest, over the voxels of
    the tube's section in this slice, of ``|m * f * (S_tube - S_tissue)|`` (``m`` the
    shading x falloff there, ``f`` the tube's fluid share of the voxel, ``S_tube`` its
    fluid signal, ``S_tissue`` the tissue signal there: background + anatomy), i.e.
    how far the tube moves a voxel from what it would be without it, before blur;
    ``sigma`` the noise standard deviation. ``snr = m * S_tube / sigma`` at the
    crossing's voxel (a full voxel); ``peak_fill`` the largest ``f``. Rician bias and
    blur are not in these figures.

    A crossing is **complete** when it is in view (1) and the slab holds a whole
    section (``|fill - 1| <= 0.01``: no tube end, air or image edge takes part of it):
    only there is the section's intensity centroid the crossing itself. A visible
    crossing that is not complete (a tube ending in the slab, a crescent) is seen, but
    its blob is off the crossing.
    """
    sr, sc_ = geo.spacing
    rows, cols = geo.shape
    for k, row in enumerate(crossings):
        visible = []
        for i, (tube, rec) in enumerate(zip(frame.tubes, row["tubes"])):
            s_tube = sc.signal * sc.tube_signal.get(tube.name, 1.0)
            rec["peak_fill"] = float(peak[k, i])
            rec["snr"] = rec["cnr"] = None
            ok = rec["status"] == "ok"
            if ok:
                r, c = rec["pixel_rc"]
                mr, mc = tube.radius_mm / sr, tube.radius_mm / sc_
                ok = mr - 0.5 <= r <= rows - 0.5 - mr and mc - 0.5 <= c <= cols - 0.5 - mc
                ri = min(max(round(r), 0), rows - 1)
                ci = min(max(round(c), 0), cols - 1)
                if noise_sigma is not None:
                    rec["snr"] = float(modulation(k, ri, ci)) * s_tube / noise_sigma
                    rec["cnr"] = float(contrast[k, i]) / noise_sigma
            in_view = ok
            ok = ok and rec["fill"] >= sc.visible_min_fill
            ok = ok and (rec["cnr"] is None or rec["cnr"] >= sc.visible_min_cnr)
            rec["visible"] = bool(ok)
            # the whole section, no tube end or air in the slab: its centroid is the crossing
            rec["complete"] = bool(in_view and abs(rec["fill"] - 1.0) <= _COMPLETE_FILL_TOL)
            if ok:
                visible.append(tube.name)
        row["visible"] = visible


def render(scenario: Scenario | str = "paper", seed: int = 0) -> Phantom:
    """Render a phantom; deterministic given the scenario and the seed.

    Parameters
    ----------
    scenario : Scenario or str
        The scenario (or a shipped scenario name / JSON path).
    seed : int
        Seed of ``numpy.random.default_rng``: pose (when random), shading direction,
        noise, drawn in that order. Anatomy and end air draw from streams of their own
        (``default_rng([seed, n])``), so that they leave those draws unchanged.

    Returns
    -------
    Phantom
        Image volume (LPS geometry), true pose and the ground-truth dictionary. Its
        ``crossings`` list, per slice, where each tube axis crosses the centre plane
        and whether that crossing is ``visible`` (see :func:`_visibility` for the
        criterion; the slice's ``visible`` lists those tubes).
    """
    sc = load_scenario(scenario) if not isinstance(scenario, Scenario) else scenario
    try:
        frame = load_frame(sc.frame)
    except ValueError as exc:
        raise InputError(f"scenario {sc.name}: {exc}") from None
    frame = _frame_with_radius(frame, sc.tube_radius_mm)
    _check_content(sc, frame)
    seed = int(seed)
    try:
        built, as_built_truth = as_built_frame(frame, sc.as_built, seed)  # what is rendered
    except InputError as exc:
        raise InputError(f"scenario {sc.name}: {exc}") from None
    rng = np.random.default_rng(seed)
    pose, pose_info = random_pose(sc, frame, rng)
    frame_centre = pose.apply(frame.centre)
    geo = slice_geometry(sc, frame_centre)
    gravity = np.asarray(sc.gravity_lps, float)
    gravity = gravity / np.linalg.norm(gravity)
    end_air = _end_air_bubbles(sc, built, seed)
    bubbles = sc.bubbles + end_air
    if end_air:
        _check_bubbles(bubbles, built, f"scenario {sc.name}", "bubbles + end_air")
    tubes, spheres, bubbles_truth = _solids(sc, built, pose, gravity, bubbles)
    fov_centre = np.asarray(
        sc.fov_centre_lps if sc.fov_centre_lps is not None else sc.frame_centre_lps, float
    )
    warp = _gradient_warp(sc, geo)
    anatomy_truth = None
    anat = None
    others = list(spheres)
    if sc.anatomy is not None:
        if warp is None:
            looked_up = _voxel_centres(geo, axes=(0, 1))
        else:  # the tissue whose signal lands at each voxel: x - D(x), first order (scenery)
            centres = _voxel_centres(geo)
            looked_up = centres - warp.displacement(centres)
        anat, vessels, anatomy_truth = _anatomy_tissue(
            sc.anatomy, geo, fov_centre, looked_up, np.random.default_rng([seed, _STREAM_ANATOMY]),
        )
        others += vessels

    profiles: dict[int, tuple[np.ndarray, np.ndarray, float]] = {}

    def profile(n: int):  # (offsets mm, weights, half sub-plane thickness mm), cached
        if n not in profiles:
            off, w = profile_samples(sc, n)
            step = float(off[1] - off[0]) if len(off) > 1 else sc.slice_thickness_mm
            profiles[n] = (off, w, step / 2)
        return profiles[n]

    s_off, s_w, s_hs = profile(sc.subplanes)
    s_half = float(np.abs(s_off).max()) + s_hs  # half-extent of the profile, mm
    n_sub = [None if t is None else _tube_subplanes(t, geo, sc, s_half) for t in tubes]
    shape = (sc.n_slices, sc.rows, sc.cols)
    fluid = np.zeros(shape, np.float64)
    weighted = np.zeros(shape, np.float64) if sc.tube_signal else None  # fluid x tube signal
    other = np.zeros(shape, np.float64)  # distractors and vessels, weighted by their signal
    other_frac = np.zeros(shape, np.float64)
    voxel_mm3 = geo.spacing[0] * geo.spacing[1] * sc.slice_thickness_mm
    tube_mm3 = np.zeros((sc.n_slices, len(tubes)))  # fluid volume of each tube in each slab
    peak = np.zeros((sc.n_slices, len(tubes)))  # largest fluid share of a voxel, per tube
    sections = []  # (slice, tube, box, fluid share) of every rendered tube section
    for k in range(sc.n_slices):
        tubes_k, others_k = tubes, others
        if warp is not None:  # the solids as imaged near this slice
            tubes_k = [None if t is None else _warped_solid(t, warp, geo, k) for t in tubes]
            others_k = [(_warped_solid(o, warp, geo, k), rel) for o, rel in others]
        for i, solid in enumerate(tubes_k):
            if solid is None:
                continue
            box = _bbox(solid, geo, k, s_half)
            if box is not None:
                r0, r1, c0, c1 = box
                t_off, t_w, t_hs = profile(n_sub[i])
                f = _render_solid(_voids_near(solid, geo, k, s_half), geo, k, t_off, t_w,
                                  sc.subrows, box, t_hs)
                fluid[k, r0:r1, c0:c1] += f
                if weighted is not None:
                    weighted[k, r0:r1, c0:c1] += sc.tube_signal.get(built.tubes[i].name, 1.0) * f
                tube_mm3[k, i] = f.sum() * voxel_mm3
                peak[k, i] = f.max()
                sections.append((k, i, box, f))
        for solid, rel in others_k:
            box = _bbox(solid, geo, k, s_half)
            if box is not None:
                r0, r1, c0, c1 = box
                if solid.kind == "sphere":
                    f = _render_solid(solid, geo, k, s_off, s_w, sc.subrows, box, s_hs)
                else:
                    t_off, t_w, t_hs = profile(_tube_subplanes(solid, geo, sc, s_half))
                    f = _render_solid(solid, geo, k, t_off, t_w, sc.subrows, box, t_hs)
                other[k, r0:r1, c0:c1] += rel * f
                other_frac[k, r0:r1, c0:c1] += f
    if weighted is not None:  # overlapping tubes: shares scaled to a full voxel at most
        weighted /= np.maximum(fluid, 1.0)
    np.minimum(fluid, 1.0, out=fluid)  # overlapping tubes at shared frame corners
    img = sc.signal * ((fluid if weighted is None else weighted) + other)
    if anat is not None:
        tissue_level = sc.background + sc.signal * anat
        img += tissue_level * np.clip(1.0 - fluid - other_frac, 0.0, 1.0)
    elif sc.background > 0:
        img += sc.background * np.clip(1.0 - fluid - other_frac, 0.0, 1.0)
    img = img.astype(np.float32)

    # Drawn even without shading, so that a seed gives the same noise either way.
    g = rng.standard_normal(3)
    g /= np.linalg.norm(g)
    shading = falloff = None
    if sc.coil_shading > 0:
        shading = _shading(sc, geo, fov_centre, g)
        img *= shading
    if sc.falloff_far != 1.0 and sc.n_slices > 1:
        falloff = (sc.falloff_far ** (np.arange(sc.n_slices) / (sc.n_slices - 1))).astype(np.float32)
        img *= falloff[:, None, None]
    if sc.psf_fwhm_mm > 0:
        sigma = (
            sc.psf_fwhm_mm * _FWHM_TO_SIGMA / geo.spacing[0],
            sc.psf_fwhm_mm * _FWHM_TO_SIGMA / geo.spacing[1],
        )
        for k in range(sc.n_slices):
            img[k] = gaussian_filter(img[k], sigma, mode="nearest", truncate=4.0)
    noise_sigma = None
    if sc.snr is not None:
        noise_sigma = sc.signal / sc.snr
        noise = rng.standard_normal((2,) + shape, dtype=np.float32)
        noise *= np.float32(noise_sigma)
        img = np.hypot(img + noise[0], noise[1])

    vol = Volume(
        img.astype(np.float32),
        geo.origins,
        geo.row_dir,
        geo.col_dir,
        geo.spacing,
        sc.slice_thickness_mm,
        source=f"phantom:{sc.name}:seed={seed}",
        meta={"phantom": sc.name, "seed": seed},
    )
    truth = {
        "generator": "zframe.phantom",
        "frame": frame.name,
        "frame_to_lps": pose.matrix.tolist(),
        "seed": seed,
        "scenario": sc.to_dict(),
        "pose": pose_info,
        "geometry": {
            "rows": sc.rows,
            "cols": sc.cols,
            "n_slices": sc.n_slices,
            "row_dir": geo.row_dir.tolist(),
            "col_dir": geo.col_dir.tolist(),
            "normal": geo.normal.tolist(),
            "pixel_spacing_mm": list(geo.spacing),
            "slice_thickness_mm": sc.slice_thickness_mm,
            "slice_step_mm": sc.slice_thickness_mm + sc.slice_gap_mm,
            "origins_lps": geo.origins.tolist(),
        },
        "noise_sigma": noise_sigma,
        "coil_shading_direction_lps": g.tolist() if sc.coil_shading > 0 else None,
        "falloff_per_slice": None if falloff is None else falloff.astype(float).tolist(),
        "tubes": [
            {
                "name": t.name,
                "kind": "parallel" if t.is_parallel else "diagonal",
                "present": tubes[i] is not None,
                "radius_mm": t.radius_mm,
                "start_lps": pose.apply(t.start).tolist(),
                "end_lps": pose.apply(t.end).tolist(),
                "fluid_range_mm": None if tubes[i] is None else [tubes[i].t0, tubes[i].t1],
                "signal": sc.signal * sc.tube_signal.get(t.name, 1.0),
                **({} if sc.as_built is None else {
                    "nominal_start_lps": pose.apply(frame.tubes[i].start).tolist(),
                    "nominal_end_lps": pose.apply(frame.tubes[i].end).tolist(),
                }),
            }
            for i, t in enumerate(built.tubes)
        ],
        "as_built": as_built_truth or None,
        "gradient": None if warp is None else {
            "scale": list(warp.scale),
            "nonlinearity_mm": list(warp.nonlinearity_mm),
            "radius_mm": warp.radius_mm,
            "isocentre_lps": list(warp.isocentre_lps),
            "model": "x_image = x + D(x), u = x - isocentre: D_x = s_x u_x + g_x u_x (u_x^2 + "
                     "u_y^2 - 4 u_z^2) / R^3, D_y = s_y u_y + g_y u_y (u_x^2 + u_y^2 - 4 u_z^2) "
                     "/ R^3, D_z = s_z u_z + g_z u_z (2 u_z^2 - 3 u_x^2 - 3 u_y^2) / (2 R^3)",
        },
        "bubbles": bubbles_truth,
        "distractors": [
            {"centre_lps": s.a.tolist(), "radius_mm": s.radius, "signal": rel} if s.kind == "sphere" else
            {"start_lps": s.a.tolist(), "end_lps": (s.a + s.t1 * s.d).tolist(), "radius_mm": s.radius,
             "signal": rel}
            for s, rel in spheres
        ],
        "anatomy": anatomy_truth,
    }
    truth["crossings"] = _crossing_truth(built, tubes, sc, pose, geo, vol, tube_mm3, warp)

    def modulation(k, r, c):  # shading x falloff (scalars or arrays for slices of slice k)
        m = 1.0 if shading is None else shading[k, r, c]
        return m * (1.0 if falloff is None else float(falloff[k]))

    contrast = np.zeros_like(peak)  # largest |change| a tube's fluid makes to a voxel
    for k, i, (r0, r1, c0, c1), f in sections:
        rs, cs = slice(r0, r1), slice(c0, c1)
        tissue = sc.background + (0.0 if anat is None else sc.signal * anat[k, rs, cs])
        s_tube = sc.signal * sc.tube_signal.get(frame.tubes[i].name, 1.0)
        contrast[k, i] = float(np.max(np.abs(modulation(k, rs, cs) * f * (s_tube - tissue))))
    _visibility(sc, frame, truth["crossings"], peak, contrast, modulation, noise_sigma, geo)
    truth["visibility"] = {
        "criterion": (
            "axis crosses the centre plane inside the fluid, cross-section inside the image; "
            "fill >= visible_min_fill; cnr >= visible_min_cnr (cnr = the largest change the "
            "tube makes to a voxel of the slice, |shading x falloff x fluid share x (tube "
            "signal - tissue signal)|, before blur, over the noise sigma). complete: in view "
            "and |fill - 1| <= 0.01 (no tube end, air or edge in the slab: centroid = crossing)"
        ),
        "min_cnr": sc.visible_min_cnr,
        "min_fill": sc.visible_min_fill,
    }
    return Phantom(vol, pose, frame, sc, seed, truth, built)


#: Package-level name (``zframe.render_phantom``) of :func:`render`.
render_phantom = render


# ============================================================================ output


def write_phantom(
    phantom: Phantom, out_dir: str | Path, nifti: bool = False, force: bool = False
) -> dict[str, Path | list[Path]]:
    """Write ``OUT_DIR/dicom/IM*.dcm``, ``OUT_DIR/truth.json`` and optionally
    ``OUT_DIR/volume.nii.gz``.

    Refuses (:class:`~zframe.errors.InputError`, nothing written) when ``out_dir``
    exists and is not empty, unless ``force``; then only the files this function writes
    (the ``dicom`` folder, ``truth.json``, ``volume.nii.gz``) are replaced. UIDs derive
    from the scenario name and seed, so the same phantom gives the same files.

    Returns
    -------
    dict
        ``{"dicom": [paths], "truth": path, "nifti": path}`` (``nifti`` only if written).
    """
    from . import io

    out = _check_out_dir(out_dir, force)
    if out.is_dir() and any(out.iterdir()):
        if (out / "dicom").is_dir():
            shutil.rmtree(out / "dicom")
        for name in ("truth.json", "volume.nii.gz"):
            if (out / name).is_file():
                (out / name).unlink()
    out.mkdir(parents=True, exist_ok=True)
    # A stable integer from name and seed: same phantom, same UIDs, same bytes.
    digest = hashlib.sha256(f"{phantom.scenario.name}:{phantom.seed}".encode()).digest()
    uid_seed = int.from_bytes(digest[:8], "big") >> 1
    dicom = io.write_dicom_series(
        phantom.volume,
        out / "dicom",
        series_description=f"zframe phantom {phantom.scenario.name} seed {phantom.seed}"[:64],
        uid_seed=uid_seed,
    )
    paths: dict[str, Path | list[Path]] = {"dicom": dicom}
    if nifti:
        paths["nifti"] = io.write_nifti(phantom.volume, out / "volume.nii.gz")
    text = json.dumps(phantom.truth, indent=1, allow_nan=False, default=_json_default)
    paths["truth"] = io.write_output(out / "truth.json", text + "\n", force=True)
    log.info("wrote phantom %s (seed %d) to %s", phantom.scenario.name, phantom.seed, out)
    return paths


def _check_out_dir(out_dir: str | Path, force: bool) -> Path:
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise InputError(f"{out}: folder is not empty; use --force to replace its phantom files")
    return out


def parse_assignment(text: str) -> tuple[str, Any]:
    """Parse a ``KEY=VALUE`` scenario override; VALUE is JSON, else a plain string.

    >>> parse_assignment("snr=null"), parse_assignment("pixel_spacing_mm=[0.6, 0.5]")
    (('snr', None), ('pixel_spacing_mm', [0.6, 0.5]))
    """
    key, sep, value = text.partition("=")
    key = key.strip().replace("-", "_")
    if not sep or not key:
        raise InputError(f"override {text!r}: expected KEY=VALUE (VALUE in JSON), e.g. snr=10")
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError:
        parsed = value.strip()
    return key, parsed


def generate(
    out_dir: str | Path,
    scenario: str | Path | Scenario = "paper",
    seed: int = 0,
    *,
    nifti: bool = False,
    force: bool = False,
    **overrides,
) -> tuple[Phantom, dict]:
    """Load a scenario (with overrides), render it and write it to ``out_dir``.

    The output folder is checked before anything is rendered, so a refused run
    (non-empty folder without ``force``) changes nothing. Returns the phantom and the
    paths from :func:`write_phantom`.
    """
    _check_out_dir(out_dir, force)
    sc = load_scenario(scenario, **overrides)
    ph = render(sc, seed)
    return ph, write_phantom(ph, out_dir, nifti=nifti, force=force)
