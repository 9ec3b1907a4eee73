"""Accuracy benchmarks: seeded simulation studies of the localization methods.

A *study* is a list of *conditions* (scenario overrides, slice choice, a known frame
move, and the (method, centre method) pairs to run); each condition is repeated for
``trials`` seeded trials. One trial renders a phantom (:func:`zframe.phantom.render`)
and localizes the frame in it (:func:`zframe.localization.localize`) once per
(method, centre method) on the **same** images, so the methods are compared on paired
data. :func:`run_benchmark` runs the trials (optionally in parallel), writes
``results.csv``, the plots, ``report.md`` and a self-contained ``report.html``.

Error metrics (every pose maps frame -> LPS, mm)
------------------------------------------------
Absolute studies compare the estimated pose ``E`` with the phantom's true pose ``T``:

- translation error (mm): ``|t_E - t_T|``, the error of the frame origin;
- rotation error (deg): the angle of ``R_T^T R_E``;
- target registration error, TRE (mm): ``|E(p) - T(p)|`` at a target ``p`` given in
  frame coordinates (default: 100 mm from the frame centre along frame +z).

The relative-motion study reproduces the seed paper's Table 1: the same frame is
rendered at a base pose ``B`` and after a known move ``M`` (in the frame's own base
coordinates, so the moved pose is ``A = B M``), each with its own noise. The recovered
move is ``M_est = B_est^-1 A_est``. Its errors are

- translation error (mm): ``|t(M_est) - t(M)|``, rotation error (deg): the angle of
  ``R(M)^T R(M_est)``, TRE (mm): ``|M_est(p) - M(p)|``;
- the paper's scalar errors, "the difference between the manufacturing parameters and
  the registration results": displacement error ``| |t(M_est)| - |t(M)| |`` (mm) and
  angular error ``| angle(M_est) - angle(M) |`` (deg).

Statistics are computed over the successful localizations only (``ok``; for relative
motion both scans must succeed); the success rate is reported beside them.

Determinism: trial ``i`` of study ``s`` uses a seed derived from ``(seed, s, i)`` only
(:func:`trial_seed`), never from the worker that runs it, and rows are sorted before
writing, so the numbers (all columns but ``seconds``) do not depend on ``workers``.
"""

from __future__ import annotations

import csv
import base64
import concurrent.futures
import dataclasses
import datetime
import html
import io
import json
import logging
import math
import platform
import re
import sys
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from .errors import InputError
from .transform import RigidTransform

__all__ = [
    "COMBOS",
    "CSV_COLUMNS",
    "Condition",
    "Study",
    "BenchConfig",
    "Stats",
    "STUDIES",
    "STUDY_GROUPS",
    "rotation_angle_deg",
    "pose_errors",
    "relative_motion",
    "relative_motion_errors",
    "summarize",
    "trial_seed",
    "build_studies",
    "run_trials",
    "aggregate",
    "write_csv",
    "read_csv",
    "run_benchmark",
    "default_target",
]

log = logging.getLogger(__name__)

METHODS = ("multi-slice", "line-fit", "single-image")
CENTRE_METHODS = ("flip", "centroid")
#: Every (method, centre method) pair: "each method with and without flipping".
COMBOS: tuple[tuple[str, str], ...] = tuple((m, c) for m in METHODS for c in CENTRE_METHODS)
FLIP_COMBOS: tuple[tuple[str, str], ...] = tuple((m, "flip") for m in METHODS)

CSV_COLUMNS = (
    "study", "condition", "parameter", "value", "scenario", "trial", "seed", "seed_after",
    "method", "centre_method", "n_slices", "n_slices_used", "error_kind",
    "translation_error_mm", "rotation_error_deg", "tre_mm",
    "displacement_error_mm", "angle_error_deg", "residual_rms_mm", "ok", "error", "seconds",
)
_FLOAT_COLUMNS = (
    "value", "translation_error_mm", "rotation_error_deg", "tre_mm",
    "displacement_error_mm", "angle_error_deg", "residual_rms_mm", "seconds",
)
_INT_COLUMNS = ("trial", "seed", "seed_after", "n_slices", "n_slices_used")
#: The error metrics summarised in every table: (column, label, unit).
METRICS = (
    ("translation_error_mm", "translation", "mm"),
    ("rotation_error_deg", "rotation", "deg"),
    ("tre_mm", "TRE", "mm"),
)


# =========================================================================== metrics


def rotation_angle_deg(rotation: np.ndarray) -> float:
    """Angle of a rotation matrix, degrees in ``[0, 180]``.

    Uses ``atan2(|axis| sin, cos)`` rather than ``arccos`` of the trace, so that the
    tiny angles of a good localization keep their precision.

    Parameters
    ----------
    rotation : (3, 3) array_like
        Rotation matrix.

    Returns
    -------
    float
        Rotation angle, degrees.

    Examples
    --------
    >>> c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    >>> round(rotation_angle_deg([[c, -s, 0], [s, c, 0], [0, 0, 1]]), 9)
    30.0
    """
    r = np.asarray(rotation, float)
    cos_a = 0.5 * (np.trace(r) - 1.0)
    sin_a = 0.5 * np.linalg.norm([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return float(np.degrees(math.atan2(sin_a, cos_a)))


def _plain(t: RigidTransform) -> RigidTransform:
    return t.with_names(None, None)


def pose_errors(estimate: RigidTransform, truth: RigidTransform, target_frame) -> tuple[float, float, float]:
    """Errors of an estimated pose against the true pose.

    Parameters
    ----------
    estimate, truth : RigidTransform
        Estimated and true poses, frame -> LPS (mm).
    target_frame : (3,) array_like
        TRE target in frame coordinates, mm.

    Returns
    -------
    translation_error_mm : float
        ``|t_est - t_true|``: error of the frame origin, mm.
    rotation_error_deg : float
        Angle of ``R_true^T R_est``, degrees.
    tre_mm : float
        ``|est(p) - true(p)|`` at the target, mm.
    """
    e, t = _plain(estimate), _plain(truth)
    p = np.asarray(target_frame, float)
    trans = float(np.linalg.norm(e.translation - t.translation))
    rot = rotation_angle_deg(t.rotation.T @ e.rotation)
    tre = float(np.linalg.norm(e.apply(p) - t.apply(p)))
    return trans, rot, tre


def relative_motion(before: RigidTransform, after: RigidTransform) -> RigidTransform:
    """The move ``M`` of a frame in its own base coordinates: ``after = before M``.

    Parameters
    ----------
    before, after : RigidTransform
        Poses (frame -> LPS, mm) at the base position and after the move.

    Returns
    -------
    RigidTransform
        ``before^-1 after``: frame-after -> frame-before coordinates (mm).
    """
    return _plain(before).inverse() @ _plain(after)


@dataclass(frozen=True)
class RelativeErrors:
    """Errors of a recovered relative motion (see the module docstring).

    Attributes
    ----------
    translation_error_mm : float
        ``|t(M_est) - t(M)|``, mm.
    rotation_error_deg : float
        Angle of ``R(M)^T R(M_est)``, degrees.
    tre_mm : float
        ``|M_est(p) - M(p)|`` at the target ``p`` (frame coordinates), mm.
    displacement_error_mm : float
        Paper's scalar error ``| |t(M_est)| - |t(M)| |``, mm.
    angle_error_deg : float
        Paper's scalar error ``| angle(M_est) - angle(M) |``, degrees.
    """

    translation_error_mm: float
    rotation_error_deg: float
    tre_mm: float
    displacement_error_mm: float
    angle_error_deg: float


def relative_motion_errors(
    before_est: RigidTransform, after_est: RigidTransform, true_move: RigidTransform, target_frame
) -> RelativeErrors:
    """Errors of the relative motion recovered from two localizations.

    Parameters
    ----------
    before_est, after_est : RigidTransform
        Estimated poses (frame -> LPS, mm) before and after the move.
    true_move : RigidTransform
        The known move ``M`` in frame base coordinates (``after = before M``).
    target_frame : (3,) array_like
        TRE target, frame coordinates, mm.

    Returns
    -------
    RelativeErrors
    """
    m_est = relative_motion(before_est, after_est)
    m = _plain(true_move)
    trans, rot, tre = pose_errors(m_est, m, target_frame)
    disp = abs(float(np.linalg.norm(m_est.translation)) - float(np.linalg.norm(m.translation)))
    ang = abs(rotation_angle_deg(m_est.rotation) - rotation_angle_deg(m.rotation))
    return RelativeErrors(trans, rot, tre, disp, ang)


@dataclass(frozen=True)
class Stats:
    """Summary of one error sample.

    Attributes
    ----------
    n : int
        Number of values.
    mean, sd, rms, p95, max : float
        Mean, sample standard deviation (``ddof = 1``; NaN for ``n < 2``), root mean
        square, 95th percentile (linear interpolation) and maximum; NaN when ``n = 0``.
    """

    n: int
    mean: float
    sd: float
    rms: float
    p95: float
    max: float


def summarize(values: Iterable[float]) -> Stats:
    """Mean, SD, RMS, 95th percentile and max of the finite values.

    Parameters
    ----------
    values : iterable of float
        Errors; NaN entries (failed localizations) are ignored.

    Returns
    -------
    Stats

    Examples
    --------
    >>> s = summarize([3.0, 4.0, float("nan")])
    >>> s.n, s.mean, round(s.rms, 6), s.max
    (2, 3.5, 3.535534, 4.0)
    """
    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], float)
    n = int(x.size)
    if n == 0:
        nan = float("nan")
        return Stats(0, nan, nan, nan, nan, nan)
    sd = float(np.std(x, ddof=1)) if n > 1 else float("nan")
    return Stats(n, float(x.mean()), sd, float(np.sqrt(np.mean(x**2))), float(np.percentile(x, 95)), float(x.max()))


def default_target(frame_centre, distance_mm: float = 100.0) -> np.ndarray:
    """The default TRE target: ``distance_mm`` from the frame centre along frame +z.

    Parameters
    ----------
    frame_centre : (3,) array_like
        Frame centre, frame coordinates (mm).
    distance_mm : float
        Distance along frame +z, mm.

    Returns
    -------
    (3,) ndarray
        Target, frame coordinates (mm).
    """
    return np.asarray(frame_centre, float) + np.array([0.0, 0.0, float(distance_mm)])


def trial_seed(seed: int, study: str, trial: int) -> tuple[int, int]:
    """The two phantom seeds of one trial, from ``(seed, study, trial)`` only.

    Parameters
    ----------
    seed : int
        Base seed of the run.
    study : str
        Study name.
    trial : int
        Trial index (0-based).

    Returns
    -------
    (int, int)
        Seed of the (base) scan and of the second scan (used by relative motion).
    """
    ss = np.random.SeedSequence([int(seed), zlib.crc32(study.encode("utf-8")), int(trial)])
    a, b = ss.generate_state(2, dtype=np.uint32)
    return int(a), int(b)


# =========================================================================== studies


@dataclass(frozen=True)
class Condition:
    """One set of imaging conditions within a study.

    Attributes
    ----------
    label : str
        Short name shown in tables, e.g. ``"snr=10"``.
    combos : tuple of (str, str)
        (method, centre method) pairs localized on each trial's images.
    scenario : str, optional
        Scenario name or file for this condition; ``None`` = the run's ``--scenario``.
    overrides : dict
        Scenario field overrides (same names and units as the scenario JSON keys).
    parameter : str
        Swept parameter name ("" when none).
    value : float, optional
        Swept parameter value (in the parameter's unit).
    slices : tuple of int, optional
        0-based slice indices passed to ``localize`` (``None`` = automatic choice).
    move : tuple, optional
        Relative-motion move ``((tx, ty, tz) mm, rotation angle deg about frame z)``
        in frame base coordinates; ``None`` for an absolute study.
    """

    label: str
    combos: tuple[tuple[str, str], ...] = COMBOS
    scenario: str | None = None
    overrides: dict = field(default_factory=dict)
    parameter: str = ""
    value: float | None = None
    slices: tuple[int, ...] | None = None
    move: tuple | None = None


@dataclass(frozen=True)
class Study:
    """A named, seeded experiment.

    Attributes
    ----------
    name : str
        Name used by ``--study`` and in ``results.csv``.
    title : str
        Title in the report.
    description : str
        What the study does (one paragraph of the report).
    conditions : tuple of Condition
    kind : str
        ``"absolute"`` (errors against the true pose) or ``"relative"`` (errors of a
        recovered relative motion).
    """

    name: str
    title: str
    description: str
    conditions: tuple[Condition, ...]
    kind: str = "absolute"


N_SLICES = (3, 4, 5, 6, 7, 9)


def move_transform(move) -> RigidTransform:
    """The rigid move of a relative-motion condition.

    Parameters
    ----------
    move : ((3,) mm, float deg)
        Translation in frame base coordinates and a rotation about the frame z axis
        through the frame origin (the rotation is applied first).

    Returns
    -------
    RigidTransform
        ``M`` with ``after = before M``.
    """
    t, angle = move
    a = math.radians(float(angle))
    rot = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return RigidTransform(rot, np.asarray(t, float))


def _evenly(n: int, total: int) -> tuple[int, ...]:
    return tuple(int(i) for i in np.unique(np.linspace(0, total - 1, n).round().astype(int)))


def _sweep(name: str, title: str, parameter: str, unit: str, values, make, scenario=None, note="") -> Study:
    conds = tuple(
        Condition(f"{parameter}={v:g}", FLIP_COMBOS, scenario, make(v), parameter, float(v)) for v in values
    )
    vals = ", ".join(f"{v:g}" for v in values)
    return Study(
        name, title,
        f"Error against {title.lower()} ({parameter} = {vals} {unit}), each method with the flipping centre "
        f"method, on the {'`' + scenario + '`' if scenario else 'run'} scenario otherwise unchanged. {note}".strip(),
        conds,
    )


def build_studies() -> dict[str, Study]:
    """Every named study, by name (in report order).

    Returns
    -------
    dict of str to Study
    """
    total = max(N_SLICES)
    studies = [
        Study(
            "methods", "Methods (paper Table 2)",
            "`multi-slice`, `line-fit` and `single-image` localized on the same images, each with the "
            "flipping (`flip`) and plain intensity-centroid (`centroid`) centre methods.",
            (Condition("all slices", COMBOS),),
        ),
        Study(
            "flipping", "Flipping centre method (paper Table 3)",
            "Each method with and without the flipping centre method on scans whose blobs are damaged: "
            "the `bubbles` scenario (air bubbles in tubes P1 and P4) and the `partial` scenario (a slab "
            "reaching past the tube ends, a partly filled and a missing tube).",
            (Condition("bubbles", COMBOS, "bubbles"), Condition("partial", COMBOS, "partial")),
        ),
        Study(
            "n-slices", "Number of images (paper Fig. 6)",
            f"One {total}-slice scan per trial; the localization uses n = {', '.join(map(str, N_SLICES))} "
            f"slices spread evenly over it (indices `round(linspace(0, {total - 1}, n))`), so every n is "
            "compared on the same images. Flipping centre method.",
            tuple(
                Condition(f"n={n}", FLIP_COMBOS, None, {"n_slices": total}, "n_slices", float(n), _evenly(n, total))
                for n in N_SLICES
            ),
        ),
        Study(
            "relative-motion", "Relative motion (paper Table 1)",
            "The same frame scanned at a random base pose B and after a known move M given in the frame's "
            "own base coordinates (moved pose A = B M; rotations about the frame z axis through the frame "
            "centre), each scan with its own noise, the field of view re-centred on the moved frame. The "
            "recovered move is M_est = B_est^-1 A_est. Errors: translation |t(M_est) - t(M)|, rotation "
            "angle of R(M)^T R(M_est), TRE |M_est(p) - M(p)|, and the paper's scalar errors "
            "(manufacturing parameter minus registration result): displacement | |t(M_est)| - |t(M)| | "
            "and angle | angle(M_est) - angle(M) |.",
            (
                Condition("translate 85 mm", FLIP_COMBOS, move=((85.0, 0.0, 0.0), 0.0)),
                Condition("rotate 5 deg", FLIP_COMBOS, move=((0.0, 0.0, 0.0), 5.0)),
                Condition("rotate 10 deg", FLIP_COMBOS, move=((0.0, 0.0, 0.0), 10.0)),
                Condition("rotate 15 deg", FLIP_COMBOS, move=((0.0, 0.0, 0.0), 15.0)),
            ),
            kind="relative",
        ),
        Study(
            "distribution", "Error distribution (paper Fig. 5)",
            "Distribution (histogram and cumulative distribution) of the errors of each method with the "
            "flipping centre method.",
            (Condition("all slices", FLIP_COMBOS),),
        ),
        _sweep("sweep-snr", "Noise (SNR)", "snr", "(signal / noise sigma)", (5, 10, 20, 40, 80),
               lambda v: {"snr": float(v)}),
        _sweep("sweep-pixel", "Pixel size", "pixel_mm", "mm", (0.25, 0.5, 0.75, 1.0, 1.5),
               lambda v: {"pixel_spacing_mm": [float(v), float(v)], "rows": int(round(128 / v)),
                          "cols": int(round(128 / v))},
               note="The matrix is resized to keep the 128 mm field of view."),
        _sweep("sweep-thickness", "Slice thickness", "thickness_mm", "mm", (1.0, 2.0, 3.0, 4.0, 5.0),
               lambda v: {"slice_thickness_mm": float(v)}),
        _sweep("sweep-tilt", "Frame tilt", "max_tilt_deg", "deg", (0.0, 5.0, 10.0, 20.0, 30.0),
               lambda v: {"max_tilt_deg": float(v)},
               note="The tilt of each trial is drawn uniformly over the cone of this half-angle."),
        _sweep("sweep-radius", "Tube radius", "tube_radius_mm", "mm", (1.5, 2.0, 3.0, 4.0, 5.0),
               lambda v: {"tube_radius_mm": float(v)}),
        _sweep("sweep-bubble", "Bubble size", "bubble_radius_mm", "mm", (0.5, 1.0, 1.5, 2.0, 2.5),
               lambda v: {"bubbles": [{"tube": "P1", "at": 0.5, "radius_mm": float(v)},
                                      {"tube": "P4", "at": 0.55, "radius_mm": float(0.6 * v)}]},
               scenario="bubbles",
               note="Bubble radius in tube P1; the bubble in P4 is 0.6 times as large."),
    ]
    return {s.name: s for s in studies}


STUDIES: dict[str, Study] = build_studies()
#: Named groups of studies accepted by ``--study``.
STUDY_GROUPS: dict[str, tuple[str, ...]] = {
    "paper": ("methods", "flipping", "n-slices", "relative-motion"),
    "sweeps": tuple(n for n in STUDIES if n.startswith("sweep-")),
    "all": tuple(STUDIES),
}


def resolve_studies(spec: str) -> list[Study]:
    """Studies named by a ``--study`` value (a name, a group, or a comma list).

    Parameters
    ----------
    spec : str
        E.g. ``"methods"``, ``"paper"``, ``"all"``, ``"methods,sweep-snr"``.

    Returns
    -------
    list of Study

    Raises
    ------
    InputError
        For an unknown name (the message lists the known ones).
    """
    names: list[str] = []
    for part in (p.strip() for p in spec.split(",")):
        if part in STUDY_GROUPS:
            names.extend(STUDY_GROUPS[part])
        elif part in STUDIES:
            names.append(part)
        else:
            raise InputError(
                f"unknown study {part!r}; studies: {', '.join(STUDIES)}; groups: {', '.join(STUDY_GROUPS)}"
            )
    return [STUDIES[n] for n in dict.fromkeys(names)]


# ===================================================================== trial runner


@dataclass(frozen=True)
class BenchConfig:
    """Parameters of a benchmark run.

    Attributes
    ----------
    scenario : str
        Scenario name or JSON file (the conditions without their own scenario).
    studies : tuple of str
        Study names, in run order.
    trials : int
        Trials per condition.
    seed : int
        Base seed.
    workers : int
        Worker processes (1 = in this process).
    target_frame : (3,) tuple of float, optional
        TRE target in frame coordinates (mm); ``None`` = ``target_distance_mm`` from
        the frame centre along frame +z.
    target_distance_mm : float
        See ``target_frame``.
    study_spec : str
        The ``--study`` value as given (for the reproduce command).
    """

    scenario: str = "paper"
    studies: tuple[str, ...] = ("methods",)
    trials: int = 20
    seed: int = 0
    workers: int = 1
    target_frame: tuple[float, float, float] | None = None
    target_distance_mm: float = 100.0
    study_spec: str = "methods"

    def command(self, out: str) -> str:
        """The ``zframe bench`` command line that reproduces this run into ``out``."""
        parts = [
            "zframe bench", f"--study {self.study_spec}", f"--scenario {self.scenario}",
            f"--trials {self.trials}", f"--seed {self.seed}", f"--workers {self.workers}",
        ]
        if self.target_frame is not None:
            parts.append("--target " + ",".join(f"{v:g}" for v in self.target_frame))
        elif self.target_distance_mm != 100.0:
            parts.append(f"--target-distance-mm {self.target_distance_mm:g}")
        parts.append(f"--out {out} --force")
        return " ".join(parts)


@dataclass(frozen=True)
class _Task:
    study: str
    kind: str
    cond_index: int
    condition: Condition
    scenario: Any  # Scenario (picklable)
    trial: int
    seeds: tuple[int, int]
    target_frame: tuple[float, float, float] | None
    target_distance_mm: float


def _target_for(task: _Task, frame_centre) -> np.ndarray:
    if task.target_frame is not None:
        return np.asarray(task.target_frame, float)
    return default_target(frame_centre, task.target_distance_mm)


def _base_row(task: _Task, method: str, centre: str) -> dict:
    c = task.condition
    n = len(c.slices) if c.slices is not None else int(task.scenario.n_slices)
    return {
        "study": task.study, "condition": c.label, "parameter": c.parameter,
        "value": c.value if c.value is not None else float("nan"),
        "scenario": task.scenario.name, "trial": task.trial, "seed": task.seeds[0],
        "seed_after": task.seeds[1] if task.kind == "relative" else -1,
        "method": method, "centre_method": centre, "n_slices": n, "error_kind": task.kind,
        "displacement_error_mm": float("nan"), "angle_error_deg": float("nan"),
    }


@dataclass(frozen=True)
class _Crash:
    """Stands in for a Localization when ``localize`` raised instead of returning a failure."""

    error: str
    ok: bool = False
    pose: None = None
    residual_rms_mm: None = None
    slices_used: tuple = ()
    timings_s: dict = field(default_factory=dict)


def _localize(volume, frame, method, centre, slices):
    """``localize``; an exception it raises is recorded as a failed trial ("exception: ...")."""
    from .localization import localize

    try:
        return localize(volume, frame, method=method, centre_method=centre,
                        slices=None if slices is None else list(slices))
    except Exception as exc:  # noqa: BLE001 - a crash is a result of the benchmark, not its end
        log.warning("localize raised %s: %s", type(exc).__name__, exc)
        return _Crash(f"exception: {type(exc).__name__}: {' '.join(str(exc).split())}")


def _run_absolute(task: _Task) -> list[dict]:
    from .phantom import render

    ph = render(task.scenario, task.seeds[0])
    target = _target_for(task, ph.frame.centre)
    rows = []
    for method, centre in task.condition.combos:
        loc = _localize(ph.volume, ph.frame, method, centre, task.condition.slices)
        row = _base_row(task, method, centre)
        if loc.ok:
            tr, rot, tre = pose_errors(loc.pose, ph.frame_to_lps, target)
        else:
            tr = rot = tre = float("nan")
        row.update(
            n_slices_used=len(loc.slices_used), translation_error_mm=tr, rotation_error_deg=rot, tre_mm=tre,
            residual_rms_mm=float("nan") if loc.residual_rms_mm is None else float(loc.residual_rms_mm),
            ok=bool(loc.ok), error=loc.error or "", seconds=float(loc.timings_s.get("total", float("nan"))),
        )
        rows.append(row)
    return rows


def _run_relative(task: _Task) -> list[dict]:
    from .phantom import render

    sc = task.scenario
    before = render(sc, task.seeds[0])
    move = move_transform(task.condition.move)
    pose_after = _plain(before.frame_to_lps) @ move
    centre_b = before.frame_to_lps.apply(before.frame.centre)
    centre_a = pose_after.apply(before.frame.centre)
    fov_b = np.asarray(sc.fov_centre_lps if sc.fov_centre_lps is not None else sc.frame_centre_lps, float)
    sc_after = sc.replace(
        frame_to_lps=pose_after.matrix.tolist(), fov_centre_lps=(fov_b + centre_a - centre_b).tolist()
    )
    after = render(sc_after, task.seeds[1])
    target = _target_for(task, before.frame.centre)
    rows = []
    for method, centre in task.condition.combos:
        lb = _localize(before.volume, before.frame, method, centre, task.condition.slices)
        la = _localize(after.volume, after.frame, method, centre, task.condition.slices)
        row = _base_row(task, method, centre)
        ok = bool(lb.ok and la.ok)
        if ok:
            e = relative_motion_errors(lb.pose, la.pose, move, target)
            vals = dataclasses.asdict(e)
        else:
            vals = {k: float("nan") for k in ("translation_error_mm", "rotation_error_deg", "tre_mm",
                                              "displacement_error_mm", "angle_error_deg")}
        rms = [x.residual_rms_mm for x in (lb, la) if x.residual_rms_mm is not None]
        row.update(vals)
        row.update(
            n_slices_used=min(len(lb.slices_used), len(la.slices_used)),
            residual_rms_mm=float(max(rms)) if rms else float("nan"), ok=ok,
            error="; ".join(f"{w}: {x.error}" for w, x in (("base", lb), ("moved", la)) if x.error),
            seconds=0.5 * (lb.timings_s.get("total", float("nan")) + la.timings_s.get("total", float("nan"))),
        )
        rows.append(row)
    return rows


def run_task(task: _Task) -> list[dict]:
    """Run one trial of one condition (top level so worker processes can pickle it).

    Parameters
    ----------
    task : _Task

    Returns
    -------
    list of dict
        One row per (method, centre method); columns :data:`CSV_COLUMNS`.
    """
    return _run_relative(task) if task.kind == "relative" else _run_absolute(task)


def make_tasks(config: BenchConfig) -> list[_Task]:
    """Every (study, condition, trial) task of a run, with its seeds.

    Parameters
    ----------
    config : BenchConfig

    Returns
    -------
    list of _Task

    Raises
    ------
    InputError
        Unknown study or scenario, or invalid overrides.
    """
    from .phantom import load_scenario

    if config.trials < 1:
        raise InputError(f"--trials must be >= 1, got {config.trials}")
    tasks = []
    for name in config.studies:
        study = STUDIES.get(name)
        if study is None:
            raise InputError(f"unknown study {name!r}; studies: {', '.join(STUDIES)}")
        for ci, cond in enumerate(study.conditions):
            sc = load_scenario(cond.scenario or config.scenario, **cond.overrides)
            for i in range(config.trials):
                tasks.append(_Task(name, study.kind, ci, cond, sc, i, trial_seed(config.seed, name, i),
                                   config.target_frame, config.target_distance_mm))
    return tasks


def _sort_key(study_order: dict, conds: dict):
    def key(row):
        m, c = row["method"], row["centre_method"]
        return (study_order[row["study"]], conds[(row["study"], row["condition"])], row["trial"],
                METHODS.index(m) if m in METHODS else len(METHODS), m,
                CENTRE_METHODS.index(c) if c in CENTRE_METHODS else len(CENTRE_METHODS), c)
    return key


def run_trials(config: BenchConfig, progress: bool = False) -> list[dict]:
    """Run every trial of a benchmark, in parallel when ``config.workers > 1``.

    Parameters
    ----------
    config : BenchConfig
    progress : bool
        Show a tqdm progress bar on stderr.

    Returns
    -------
    list of dict
        Rows sorted by (study, condition, trial, method, centre method); the same
        numbers for any worker count (but for ``seconds``).
    """
    from tqdm import tqdm

    from . import localization, phantom  # noqa: F401  (imported once, before workers fork)

    tasks = make_tasks(config)
    if config.workers < 1:
        raise InputError(f"--workers must be >= 1, got {config.workers}")
    rows: list[dict] = []
    bar = tqdm(total=len(tasks), desc="zframe bench", unit="trial", disable=not progress, file=sys.stderr)
    try:
        if config.workers == 1:
            for t in tasks:
                rows.extend(run_task(t))
                bar.update(1)
        else:
            with concurrent.futures.ProcessPoolExecutor(max_workers=config.workers) as pool:
                futures = [pool.submit(run_task, t) for t in tasks]
                for fut in concurrent.futures.as_completed(futures):
                    rows.extend(fut.result())
                    bar.update(1)
    finally:
        bar.close()
    order = {n: i for i, n in enumerate(config.studies)}
    conds = {(s, c.label): i for s in config.studies for i, c in enumerate(STUDIES[s].conditions)}
    rows.sort(key=_sort_key(order, conds))
    return rows


# ========================================================================= CSV I/O


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "" if not math.isfinite(v) else repr(v)
    return str(v)


def write_csv(rows: Sequence[dict], path: str | Path) -> Path:
    """Write rows to ``path`` with the columns :data:`CSV_COLUMNS` (NaN as empty).

    Parameters
    ----------
    rows : sequence of dict
    path : str or Path

    Returns
    -------
    Path
    """
    path = Path(path)
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for r in rows:
            w.writerow([_fmt(r[c]) for c in CSV_COLUMNS])
    return path


def read_csv(path: str | Path) -> list[dict]:
    """Read a ``results.csv`` back into typed rows (empty floats as NaN).

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    list of dict
    """
    out = []
    with Path(path).open(newline="", encoding="utf-8") as f:
        for r in csv.DictReader(f):
            row: dict[str, Any] = dict(r)
            for c in _FLOAT_COLUMNS:
                row[c] = float(r[c]) if r[c] != "" else float("nan")
            for c in _INT_COLUMNS:
                row[c] = int(r[c])
            row["ok"] = r["ok"] == "true"
            out.append(row)
    return out


# ===================================================================== aggregation


@dataclass(frozen=True)
class Group:
    """Aggregated results of one (study, condition, method, centre method).

    Attributes
    ----------
    study, condition, method, centre_method : str
    value : float
        Swept parameter value (NaN when none).
    n_trials, n_ok : int
        Trials run and successful localizations.
    stats : dict of str to Stats
        Per metric column (``translation_error_mm``, ..., and for relative motion
        ``displacement_error_mm`` and ``angle_error_deg``).
    median_seconds : float
        Median time per localization, s.
    """

    study: str
    condition: str
    method: str
    centre_method: str
    value: float
    n_trials: int
    n_ok: int
    stats: dict
    median_seconds: float

    @property
    def success_rate(self) -> float:
        """Fraction of successful trials."""
        return self.n_ok / self.n_trials if self.n_trials else float("nan")

    @property
    def name(self) -> str:
        """``method/centre_method``."""
        return f"{self.method}/{self.centre_method}"


def aggregate(rows: Sequence[dict]) -> list[Group]:
    """Group rows by (study, condition, method, centre method) and summarise them.

    Parameters
    ----------
    rows : sequence of dict
        Rows as produced by :func:`run_trials` or :func:`read_csv`.

    Returns
    -------
    list of Group
        In the order the groups first appear.
    """
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["study"], r["condition"], r["method"], r["centre_method"]), []).append(r)
    out = []
    for (study, cond, method, centre), rs in groups.items():
        ok = [r for r in rs if r["ok"]]
        cols = [m[0] for m in METRICS]
        if rs[0]["error_kind"] == "relative":
            cols += ["displacement_error_mm", "angle_error_deg"]
        stats = {c: summarize(r[c] for r in ok) for c in cols}
        secs = [r["seconds"] for r in rs if math.isfinite(r["seconds"])]
        out.append(Group(study, cond, method, centre, rs[0]["value"], len(rs), len(ok), stats,
                         float(np.median(secs)) if secs else float("nan")))
    return out


# ====================================================================== narrative


def _pct(a: float, b: float) -> str:
    """How much lower (or higher) ``a`` is than ``b``, in words."""
    if not (math.isfinite(a) and math.isfinite(b)) or b == 0:
        return "not comparable"
    d = (b - a) / b * 100.0
    if abs(d) < 0.05:
        return "equal to"
    return f"{abs(d):.1f}% {'lower' if d > 0 else 'higher'} than"


def _g(x: float, unit: str = "") -> str:
    if not math.isfinite(x):
        return "n/a"
    return f"{x:.4g}" + (f" {unit}" if unit else "")


def paired_comparison(rows: Sequence[dict], a: tuple[str, str], b: tuple[str, str], column: str,
                      study: str, condition: str) -> tuple[int, int, int, float]:
    """Paired comparison of two (method, centre) pairs on the same trials.

    Parameters
    ----------
    rows : sequence of dict
    a, b : (str, str)
        (method, centre method) pairs.
    column : str
        Error column.
    study, condition : str
        Which trials.

    Returns
    -------
    (int, int, int, float)
        Trials where ``a`` is lower, where ``b`` is lower, ties, and the two-sided
        Wilcoxon signed-rank p-value (NaN when it cannot be computed).
    """
    va, vb = {}, {}
    for r in rows:
        if r["study"] != study or r["condition"] != condition or not r["ok"]:
            continue
        key = (r["method"], r["centre_method"])
        if key == a:
            va[r["trial"]] = r[column]
        elif key == b:
            vb[r["trial"]] = r[column]
    common = sorted(set(va) & set(vb))
    x = np.array([va[t] for t in common])
    y = np.array([vb[t] for t in common])
    a_low, b_low = int(np.sum(x < y)), int(np.sum(y < x))
    ties = len(common) - a_low - b_low
    p = float("nan")
    if a_low + b_low >= 6:
        from scipy.stats import wilcoxon

        p = float(wilcoxon(x, y, zero_method="wilcox").pvalue)
    return a_low, b_low, ties, p


def ranking_sentences(groups: Sequence[Group], rows: Sequence[dict], column: str, label: str, unit: str) -> list[str]:
    """Sentences naming the best (method, centre) of one condition by mean error.

    Parameters
    ----------
    groups : sequence of Group
        The groups of one (study, condition).
    rows : sequence of dict
        All rows (for the paired comparison).
    column, label, unit : str
        Error column, its name and unit.

    Returns
    -------
    list of str
    """
    ranked = sorted((g for g in groups if math.isfinite(g.stats[column].mean)),
                    key=lambda g: g.stats[column].mean)
    if not ranked:
        return [f"No method produced a {label} error (every localization failed)."]
    noun = label if label == "TRE" else f"{label} error"
    best = ranked[0]
    out = [f"**{best.name}** has the lowest mean {noun}, {_g(best.stats[column].mean, unit)}"]
    if len(ranked) > 1:
        second = next((g for g in ranked[1:] if g.stats[column].mean != best.stats[column].mean), None)
        if second is None:
            out[0] += ", tied with every other pair"
        else:
            out[0] += (f", {_pct(best.stats[column].mean, second.stats[column].mean)} the next best, "
                       f"{second.name} ({_g(second.stats[column].mean, unit)})")
            lo, hi, ties, p = paired_comparison(rows, (best.method, best.centre_method),
                                                (second.method, second.centre_method), column,
                                                best.study, best.condition)
            ptxt = ""
            if math.isfinite(p):
                ptxt = f", Wilcoxon signed-rank p = {p:.2g}" + (" (not significant at 5%)" if p >= 0.05 else "")
            out[0] += (f"; on the same images it is lower in {lo} trials, higher in {hi} and tied in "
                       f"{ties}{ptxt}")
            if best.n_ok != second.n_ok:
                out[0] += (f" (success {best.n_ok}/{best.n_trials} vs {second.n_ok}/{second.n_trials}: the means "
                           "are over different trials)")
    out[0] += "."
    return out


def head_to_head(groups: Sequence[Group], a: str, b: str, centre: str, column: str, label: str, unit: str) -> str:
    """One sentence comparing methods ``a`` and ``b`` (same centre method) by mean error."""
    ga = next((g for g in groups if g.method == a and g.centre_method == centre), None)
    gb = next((g for g in groups if g.method == b and g.centre_method == centre), None)
    if ga is None or gb is None:
        return ""
    ma, mb = ga.stats[column].mean, gb.stats[column].mean
    if not (math.isfinite(ma) and math.isfinite(mb)):
        return f"{a} vs {b} ({centre}): not comparable (no successful localizations for one of them)."
    if ma == mb:
        return f"{a} and {b} ({centre}) have the same mean {label} error, {_g(ma, unit)}."
    win, lose, mw, ml = (a, b, ma, mb) if ma < mb else (b, a, mb, ma)
    text = f"{win} beats {lose} ({centre}) on mean {label} error: {_g(mw, unit)}, {_pct(mw, ml)} {_g(ml, unit)}"
    if ga.n_ok != gb.n_ok:
        text += f" (success {a} {ga.n_ok}/{ga.n_trials}, {b} {gb.n_ok}/{gb.n_trials}: means over different trials)"
    return text + "."


# =========================================================================== report


@dataclass
class _Doc:
    """Report blocks, rendered both as Markdown and as HTML."""

    blocks: list = field(default_factory=list)

    def h(self, level: int, text: str):
        self.blocks.append(("h", level, text))

    def p(self, text: str):
        self.blocks.append(("p", text))

    def bullets(self, items: Sequence[str]):
        if items:
            self.blocks.append(("ul", list(items)))

    def code(self, text: str):
        self.blocks.append(("code", text))

    def table(self, header: Sequence[str], rows: Sequence[Sequence[str]]):
        self.blocks.append(("table", list(header), [list(r) for r in rows]))

    def image(self, name: str, png: bytes, caption: str):
        self.blocks.append(("img", name, png, caption))

    def markdown(self) -> str:
        out = []
        for b in self.blocks:
            if b[0] == "h":
                out.append("#" * b[1] + " " + b[2])
            elif b[0] == "p":
                out.append(b[1])
            elif b[0] == "ul":
                out.append("\n".join(f"- {x}" for x in b[1]))
            elif b[0] == "code":
                out.append("```\n" + b[1] + "\n```")
            elif b[0] == "table":
                lines = ["| " + " | ".join(b[1]) + " |", "|" + "|".join("---" for _ in b[1]) + "|"]
                lines += ["| " + " | ".join(r) + " |" for r in b[2]]
                out.append("\n".join(lines))
            elif b[0] == "img":
                out.append(f"![{b[3]}]({b[1]})\n\n*{b[3]}*")
        return "\n\n".join(out) + "\n"

    def html(self, title: str) -> str:
        def inline(text: str) -> str:
            # Only the Markdown the report uses: **bold** and `code`.
            t = html.escape(text)
            parts = t.split("**")
            t = "".join(f"<b>{x}</b>" if i % 2 else x for i, x in enumerate(parts))
            parts = t.split("`")
            return "".join(f"<code>{x}</code>" if i % 2 else x for i, x in enumerate(parts))

        out = [
            "<!DOCTYPE html>", "<html><head><meta charset='utf-8'>", f"<title>{html.escape(title)}</title>",
            "<style>body{font-family:sans-serif;max-width:70em;margin:auto;padding:1em}"
            "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:2px 6px;"
            "text-align:right}th{background:#eee}pre{background:#f4f4f4;padding:.5em;overflow-x:auto}"
            "img{max-width:100%}</style>", "</head><body>",
        ]
        for b in self.blocks:
            if b[0] == "h":
                out.append(f"<h{b[1]}>{inline(b[2])}</h{b[1]}>")
            elif b[0] == "p":
                out.append(f"<p>{inline(b[1])}</p>")
            elif b[0] == "ul":
                out.append("<ul>" + "".join(f"<li>{inline(x)}</li>" for x in b[1]) + "</ul>")
            elif b[0] == "code":
                out.append(f"<pre>{html.escape(b[1])}</pre>")
            elif b[0] == "table":
                out.append("<table><tr>" + "".join(f"<th>{inline(x)}</th>" for x in b[1]) + "</tr>")
                out += ["<tr>" + "".join(f"<td>{inline(x)}</td>" for x in r) + "</tr>" for r in b[2]]
                out.append("</table>")
            elif b[0] == "img":
                data = base64.b64encode(b[2]).decode("ascii")
                out.append(f"<figure><img alt='{html.escape(b[3])}' src='data:image/png;base64,{data}'>"
                           f"<figcaption>{inline(b[3])}</figcaption></figure>")
        out.append("</body></html>")
        return "\n".join(out) + "\n"


def _git_state() -> str:
    """``commit`` of the zframe source tree, plus the zframe files changed since (if any)."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "zframe", "phantoms"], cwd=root,
                               capture_output=True, text=True, timeout=10, check=True).stdout.split("\n")
    except (OSError, subprocess.SubprocessError):
        return ""
    changed = sorted(line[3:] for line in dirty if line.strip() and line[3:] != "zframe/bench.py")
    return head + (f" (uncommitted changes in: {', '.join(changed)})" if changed else "")


def software_versions() -> dict[str, str]:
    """Versions of Python, zframe and the libraries the benchmark depends on."""
    from importlib import metadata

    from . import __version__

    v = {"python": platform.python_version(), "platform": platform.platform(), "zframe": __version__}
    git = _git_state()
    if git:
        v["zframe git"] = git
    for pkg in ("numpy", "scipy", "matplotlib", "pydicom", "scikit-image", "opencv-python-headless", "tqdm"):
        try:
            v[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            v[pkg] = "not installed"
    return v


def _stats_header(unit_cols=METRICS) -> list[str]:
    h = ["method / centre", "success"]
    for _, label, unit in unit_cols:
        h += [f"{label} mean ({unit})", f"SD", f"RMS", f"95%", f"max"]
    return h + ["median s / loc."]


def _stats_row(g: Group, cols=METRICS, first: str | None = None) -> list[str]:
    r = [first or g.name, f"{g.n_ok}/{g.n_trials} ({100 * g.success_rate:.0f}%)"]
    for c, _, _ in cols:
        s = g.stats[c]
        r += [_g(s.mean), _g(s.sd), _g(s.rms), _g(s.p95), _g(s.max)]
    return r + [f"{g.median_seconds:.3f}"]


def _by(groups, **kw):
    return [g for g in groups if all(getattr(g, k) == v for k, v in kw.items())]


# ============================================================================ plots


def _mpl():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    _mpl().close(fig)
    return buf.getvalue()


def _ok_values(rows, study, condition, method, centre, column) -> np.ndarray:
    return np.array([r[column] for r in rows if r["study"] == study and r["condition"] == condition
                     and r["method"] == method and r["centre_method"] == centre and r["ok"]
                     and math.isfinite(r[column])], float)


def plot_method_comparison(rows, groups, study: str, condition: str) -> bytes:
    """Box plots of the three errors per (method, centre method) of one condition."""
    plt = _mpl()
    gs = _by(groups, study=study, condition=condition)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.8))
    for ax, (col, label, unit) in zip(axes, METRICS):
        data = [_ok_values(rows, study, condition, g.method, g.centre_method, col) for g in gs]
        labels = [g.name.replace("/", "\n") for g in gs]
        keep = [i for i, d in enumerate(data) if d.size]
        if keep:
            ax.boxplot([data[i] for i in keep], showmeans=True)
            ax.set_xticks(range(1, len(keep) + 1), [labels[i] for i in keep], fontsize=8, rotation=30)
        ax.set_ylabel(f"{label} error ({unit})")
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(f"{study}: {condition} (box: quartiles, whiskers 1.5 IQR, triangle: mean)")
    return _png(fig)


def plot_distribution(rows, groups, study: str, condition: str, column="translation_error_mm",
                      label="translation", unit="mm") -> bytes:
    """Histogram and empirical CDF of one error, per method (flipping centre method when run)."""
    plt = _mpl()
    gs = _by(groups, study=study, condition=condition)
    if any(g.centre_method == "flip" for g in gs):
        gs = [g for g in gs if g.centre_method == "flip"]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.2))
    allv = [_ok_values(rows, study, condition, g.method, g.centre_method, column) for g in gs]
    vmax = max((float(v.max()) for v in allv if v.size), default=1.0)
    bins = np.linspace(0.0, vmax * 1.02 if vmax > 0 else 1.0, 30)
    for g, v in zip(gs, allv):
        if not v.size:
            continue
        a1.hist(v, bins=bins, histtype="step", density=True, label=g.name, linewidth=1.4)
        x = np.sort(v)
        a2.step(x, np.arange(1, x.size + 1) / x.size, where="post", label=g.name)
    a1.set_xlabel(f"{label} error ({unit})")
    a1.set_ylabel("probability density")
    a2.set_xlabel(f"{label} error ({unit})")
    a2.set_ylabel("cumulative fraction")
    for a in (a1, a2):
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.suptitle(f"{study}: distribution of the {label} error")
    return _png(fig)


def plot_vs_parameter(groups, study: str, xlabel: str, log_x: bool = False) -> bytes:
    """Mean error (bars: SD) against the swept parameter, one line per method."""
    plt = _mpl()
    gs = _by(groups, study=study)
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2))
    names = list(dict.fromkeys(g.name for g in gs))
    for ax, (col, label, unit) in zip(axes, METRICS):
        for k, name in enumerate(names):
            pts = sorted((g.value, g.stats[col].mean, g.stats[col].sd) for g in gs if g.name == name)
            x = np.array([p[0] for p in pts])
            y = np.array([p[1] for p in pts])
            e = np.nan_to_num(np.array([p[2] for p in pts]))
            # A small horizontal offset keeps overlapping error bars readable.
            shift = (k - (len(names) - 1) / 2) * 0.012
            xs = x * (1 + 4 * shift) if log_x else x + shift * (np.ptp(x) if x.size > 1 else 1.0)
            ax.errorbar(xs, y, yerr=e, marker="o", capsize=3, label=name)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(f"mean {label} error ({unit})")
        if log_x:
            ax.set_xscale("log")
            ax.minorticks_off()
        values = sorted({g.value for g in gs})
        ax.set_xticks(values, [f"{v:g}" for v in values])
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{study}: mean error (bars: 1 SD) against {xlabel}")
    return _png(fig)


def plot_conditions(groups, study: str, cols=METRICS) -> bytes:
    """Grouped bars of the mean error per condition and (method, centre method)."""
    plt = _mpl()
    gs = _by(groups, study=study)
    conds = list(dict.fromkeys(g.condition for g in gs))
    names = list(dict.fromkeys(g.name for g in gs))
    fig, axes = plt.subplots(1, len(cols), figsize=(4.4 * len(cols), 4.2))
    w = 0.8 / max(len(names), 1)
    for ax, (col, label, unit) in zip(np.atleast_1d(axes), cols):
        for k, name in enumerate(names):
            y = [next((g.stats[col].mean for g in gs if g.condition == c and g.name == name), np.nan)
                 for c in conds]
            e = [next((g.stats[col].sd for g in gs if g.condition == c and g.name == name), np.nan)
                 for c in conds]
            ax.bar(np.arange(len(conds)) + (k - (len(names) - 1) / 2) * w, y, w, yerr=np.nan_to_num(e),
                   capsize=2, label=name)
        ax.set_xticks(range(len(conds)), conds, fontsize=8, rotation=20)
        ax.set_ylabel(f"mean {label} error ({unit})")
        ax.grid(axis="y", alpha=0.3)
    handles, labels = np.atleast_1d(axes)[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(names), 6), fontsize=8,
               bbox_to_anchor=(0.5, -0.06))
    fig.suptitle(f"{study}: mean error (bars: 1 SD)")
    return _png(fig)


# ========================================================================= sections


def _section_absolute(doc: _Doc, study: Study, rows, groups, figures: dict):
    for cond in study.conditions:
        gs = _by(groups, study=study.name, condition=cond.label)
        if not gs:
            continue
        if len(study.conditions) > 1:
            doc.h(3, f"{study.name}: {cond.label}")
        doc.table(_stats_header(), [_stats_row(g) for g in gs])
        items = []
        for col, label, unit in METRICS:
            items += ranking_sentences(gs, rows, col, label, unit)
        methods = {g.method for g in gs}
        for centre in dict.fromkeys(g.centre_method for g in gs):
            if {"multi-slice", "line-fit"} <= methods:
                items.append(head_to_head(gs, "multi-slice", "line-fit", centre, "translation_error_mm",
                                          "translation", "mm"))
            if {"multi-slice", "single-image"} <= methods:
                items.append(head_to_head(gs, "multi-slice", "single-image", centre, "translation_error_mm",
                                          "translation", "mm"))
        if len({g.centre_method for g in gs}) > 1:
            for m in dict.fromkeys(g.method for g in gs):
                items.append(_flip_sentence(gs, m))
        doc.bullets([x for x in items if x])


def _flip_sentence(gs: Sequence[Group], method: str) -> str:
    f = next((g for g in gs if g.method == method and g.centre_method == "flip"), None)
    c = next((g for g in gs if g.method == method and g.centre_method == "centroid"), None)
    if f is None or c is None:
        return ""
    parts = []
    for col, label, unit in METRICS:
        a, b = f.stats[col].mean, c.stats[col].mean
        rel = _pct(a, b)
        change = rel if rel in ("not comparable", "equal to") else rel.removesuffix(" than")
        change = {"equal to": "identical"}.get(change, change)
        parts.append(f"{label} {_g(a, unit)} with vs {_g(b, unit)} without ({change})")
    succ = f"success {f.n_ok}/{f.n_trials} with flipping vs {c.n_ok}/{c.n_trials} without"
    return f"{method}, flipping vs not: " + "; ".join(parts) + f"; {succ}."


def _section_n_slices(doc: _Doc, study: Study, rows, groups):
    gs = _by(groups, study=study.name)
    doc.table(["n slices"] + _stats_header()[0:1] + _stats_header()[1:],
              [[f"{g.value:g}"] + _stats_row(g) for g in gs])
    items = []
    for name in dict.fromkeys(g.name for g in gs):
        pts = sorted((g.value, g.stats["translation_error_mm"].mean, g.stats["rotation_error_deg"].mean)
                     for g in gs if g.name == name)
        (n0, t0, r0), (n1, t1, r1) = pts[0], pts[-1]
        best = min(pts, key=lambda p: p[1] if math.isfinite(p[1]) else math.inf)
        items.append(
            f"{name}: mean translation error {_g(t0, 'mm')} with {n0:g} slices and {_g(t1, 'mm')} with {n1:g} "
            f"({_pct(t1, t0)} with {n0:g}); rotation {_g(r0, 'deg')} -> {_g(r1, 'deg')}; lowest mean "
            f"translation error at n = {best[0]:g}."
        )
    for n in dict.fromkeys(g.value for g in gs):
        sub = [g for g in gs if g.value == n]
        win = min(sub, key=lambda g: g.stats["translation_error_mm"].mean
                  if math.isfinite(g.stats["translation_error_mm"].mean) else math.inf)
        items.append(f"n = {n:g}: lowest mean translation error {win.name} "
                     f"({_g(win.stats['translation_error_mm'].mean, 'mm')}).")
    doc.bullets(items)


_REL_COLS = (
    ("displacement_error_mm", "displacement (paper)", "mm"),
    ("angle_error_deg", "angle (paper)", "deg"),
) + METRICS


def _section_relative(doc: _Doc, study: Study, rows, groups):
    gs = _by(groups, study=study.name)
    doc.p("The paper's scalar errors (difference of the displacement length and of the rotation angle):")
    doc.table(["move"] + _stats_header(_REL_COLS[:2]), [[g.condition] + _stats_row(g, _REL_COLS[:2]) for g in gs])
    doc.p("Full errors of the recovered move (vector translation difference, residual rotation, TRE):")
    doc.table(["move"] + _stats_header(METRICS), [[g.condition] + _stats_row(g, METRICS) for g in gs])
    items = []
    for name in dict.fromkeys(g.name for g in gs):
        sub = [g for g in gs if g.name == name]
        d = summarize(r["displacement_error_mm"] for r in rows if r["study"] == study.name and r["ok"]
                      and f"{r['method']}/{r['centre_method']}" == name)
        a = summarize(r["angle_error_deg"] for r in rows if r["study"] == study.name and r["ok"]
                      and f"{r['method']}/{r['centre_method']}" == name)
        n_ok, n = sum(g.n_ok for g in sub), sum(g.n_trials for g in sub)
        items.append(f"{name}, all moves pooled ({n_ok}/{n} pairs): displacement error mean {_g(d.mean, 'mm')}, "
                     f"SD {_g(d.sd, 'mm')}, RMS {_g(d.rms, 'mm')}, max {_g(d.max, 'mm')}; angular error mean "
                     f"{_g(a.mean, 'deg')}, max {_g(a.max, 'deg')} (paper, real scans: 0.27 mm, SD 0.18 mm, "
                     f"RMS 0.33 mm; 0.13 deg).")
    for cond in study.conditions:
        sub = [g for g in gs if g.condition == cond.label]
        items += [f"{cond.label}: " + s
                  for s in ranking_sentences(sub, rows, "translation_error_mm", "relative translation", "mm")]
    doc.bullets(items)


def _section_sweep(doc: _Doc, study: Study, rows, groups):
    gs = _by(groups, study=study.name)
    param = study.conditions[0].parameter
    doc.table([param] + _stats_header(), [[f"{g.value:g}"] + _stats_row(g) for g in gs])
    items = []
    for cond in study.conditions:
        sub = [g for g in gs if g.condition == cond.label]
        items += [f"{cond.label}: " + s for s in ranking_sentences(sub, rows, "translation_error_mm",
                                                                  "translation", "mm")]
    doc.bullets(items)


def build_report(config: BenchConfig, rows: Sequence[dict], out: str, started: str,
                 elapsed_s: float, versions: dict | None = None, note: str = "") -> tuple[_Doc, dict[str, bytes]]:
    """Assemble the report blocks and the PNG figures of a run.

    Parameters
    ----------
    config : BenchConfig
    rows : sequence of dict
    out : str
        Output folder as given (for the reproduce command).
    started : str
        Start time (ISO 8601, UTC).
    elapsed_s : float
        Wall time of the trials, s.
    versions : dict, optional
        Software versions of the run (default: :func:`software_versions` now).
    note : str
        Extra sentence after the introduction (e.g. that the report was re-rendered).

    Returns
    -------
    (_Doc, dict of str to bytes)
        The document and the figures by file name.
    """
    groups = aggregate(rows)
    figures: dict[str, bytes] = {}
    doc = _Doc()
    doc.h(1, "zframe accuracy benchmark")
    doc.p(f"Simulated with `zframe.phantom`; every number below was computed from this run's `results.csv` "
          f"({len(rows)} rows). Started {started}; trials took {elapsed_s:.0f} s on {config.workers} worker(s)."
          + (f" {note}" if note else ""))
    if "methods" in config.studies:
        cond = STUDIES["methods"].conditions[0].label
        gs = _by(groups, study="methods", condition=cond)
        doc.h(2, "Headline (study `methods`, same images for every method)")
        items = []
        for col, label, unit in METRICS:
            items += ranking_sentences(gs, rows, col, label, unit)
        items.append(head_to_head(gs, "multi-slice", "line-fit", "flip", "translation_error_mm", "translation", "mm"))
        items.append(head_to_head(gs, "multi-slice", "single-image", "flip", "translation_error_mm",
                                  "translation", "mm"))
        doc.bullets([x for x in items if x])
    doc.h(2, "Reproduce")
    doc.code(config.command(out))
    doc.h(2, "Parameters")
    tgt = (f"({', '.join(f'{v:g}' for v in config.target_frame)}) mm in frame coordinates"
           if config.target_frame is not None else
           f"{config.target_distance_mm:g} mm from the frame centre along frame +z")
    doc.bullets([
        f"studies: {', '.join(config.studies)}",
        f"scenario: `{config.scenario}` (conditions naming their own scenario use it instead)",
        f"trials per condition: {config.trials}; base seed: {config.seed}; workers: {config.workers}",
        f"TRE target: {tgt}",
        "errors: translation |t_est - t_true| of the frame origin (mm); rotation angle of R_true^T R_est (deg); "
        "TRE |est(p) - true(p)| (mm). Statistics over successful localizations; SD with ddof = 1; 95% = "
        "95th percentile; time = median wall time of one `localize` call.",
    ])
    doc.h(2, "Software")
    doc.table(["package", "version"], [[k, v] for k, v in (versions or software_versions()).items()])

    for name in config.studies:
        study = STUDIES[name]
        doc.h(2, study.title)
        doc.p(f"Study `{study.name}`. {study.description}")
        if name == "n-slices":
            _section_n_slices(doc, study, rows, groups)
            figures["n_slices.png"] = plot_vs_parameter(groups, name, "number of slices used")
            doc.image("n_slices.png", figures["n_slices.png"], "Error against the number of slices used")
        elif study.kind == "relative":
            _section_relative(doc, study, rows, groups)
            figures["relative_motion.png"] = plot_conditions(groups, name, _REL_COLS[:2] + METRICS[:1])
            doc.image("relative_motion.png", figures["relative_motion.png"],
                      "Relative-motion errors per move")
        elif name.startswith("sweep-"):
            _section_sweep(doc, study, rows, groups)
            fn = f"{name}.png"
            figures[fn] = plot_vs_parameter(groups, name, study.conditions[0].parameter,
                                            log_x=name == "sweep-snr")
            doc.image(fn, figures[fn], f"Error against {study.conditions[0].parameter}")
        else:
            _section_absolute(doc, study, rows, groups, figures)
            if name == "flipping":
                figures["flipping.png"] = plot_conditions(groups, name)
                doc.image("flipping.png", figures["flipping.png"], "Mean errors with and without flipping")
            else:
                cond = study.conditions[0].label
                if name == "methods":
                    figures["methods.png"] = plot_method_comparison(rows, groups, name, cond)
                    doc.image("methods.png", figures["methods.png"], "Method comparison (same images)")
                fn = "distribution.png" if name == "distribution" else f"{name}_distribution.png"
                figures[fn] = plot_distribution(rows, groups, name, cond)
                doc.image(fn, figures[fn], "Distribution of the translation error (histogram and CDF), "
                          "flipping centre method")
    _section_failures(doc, rows)
    return doc, figures


def _section_failures(doc: _Doc, rows: Sequence[dict]) -> None:
    """Count of failed localizations per study, method and reason (numbers as N, first 110 characters)."""
    counts: dict[tuple, int] = {}
    for r in rows:
        if not r["ok"]:
            # Numbers vary from trial to trial: group the messages by their wording.
            reason = re.sub(r"\d+(\.\d+)?", "N", r["error"] or "no pose")[:110]
            key = (r["study"], r["condition"], f"{r['method']}/{r['centre_method']}", reason)
            counts[key] = counts.get(key, 0) + 1
    doc.h(2, "Failures")
    if not counts:
        doc.p("Every localization of this run succeeded.")
        return
    crashes = sum(n for k, n in counts.items() if k[3].startswith("exception:"))
    doc.p(f"{sum(counts.values())} of {len(rows)} rows failed"
          + (f", {crashes} of them because `localize` raised an exception" if crashes else "")
          + "; the full messages are in the `error` column of `results.csv`.")
    doc.table(["study", "condition", "method / centre", "count", "reason"],
              [[k[0], k[1], k[2], str(n), k[3].replace("|", "/")] for k, n in
               sorted(counts.items(), key=lambda kv: (kv[0][0], kv[0][1], kv[0][2], -kv[1]))])


# ============================================================================== run


def check_out_dir(out: str | Path, force: bool) -> Path:
    """Refuse an existing non-empty output folder unless ``force``; create it.

    Parameters
    ----------
    out : str or Path
    force : bool

    Returns
    -------
    Path

    Raises
    ------
    InputError
        ``out`` is a file, or a non-empty folder and ``force`` is false.
    """
    p = Path(out)
    if p.exists() and not p.is_dir():
        raise InputError(f"--out {p} exists and is not a folder")
    if p.is_dir() and any(p.iterdir()) and not force:
        raise InputError(f"--out {p} is not empty; pass --force to overwrite the benchmark files in it")
    p.mkdir(parents=True, exist_ok=True)
    return p


def run_benchmark(config: BenchConfig, out: str | Path, *, force: bool = False,
                  progress: bool = False) -> dict[str, Path]:
    """Run a benchmark and write ``results.csv``, the PNGs, ``report.md`` and ``report.html``.

    Parameters
    ----------
    config : BenchConfig
    out : str or Path
        Output folder (must be empty unless ``force``).
    force : bool
        Overwrite the benchmark files in a non-empty ``out`` (other files are kept).
    progress : bool
        tqdm progress bar on stderr.

    Returns
    -------
    dict of str to Path
        Written files by name.
    """
    import time

    make_tasks(config)  # validate studies and scenarios before touching the folder
    out_dir = check_out_dir(out, force)
    started = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    t0 = time.perf_counter()
    rows = run_trials(config, progress=progress)
    elapsed = time.perf_counter() - t0
    log.info("%d rows in %.1f s", len(rows), elapsed)
    written = {"results.csv": write_csv(rows, out_dir / "results.csv")}
    versions = software_versions()
    run = {"config": dataclasses.asdict(config), "out": str(out), "started": started, "elapsed_s": elapsed,
           "versions": versions}
    (out_dir / "run.json").write_text(json.dumps(run, indent=2) + "\n", encoding="utf-8")
    written["run.json"] = out_dir / "run.json"
    written.update(write_report(config, rows, out_dir, str(out), started, elapsed, versions))
    return written


def rewrite_report(out_dir: str | Path) -> dict[str, Path]:
    """Rebuild the report and plots of a finished run from its ``results.csv`` and ``run.json``.

    The numbers come from the stored CSV (nothing is re-run), so this is how a change to
    the report layout is applied to a committed run.

    Parameters
    ----------
    out_dir : str or Path
        Folder written by :func:`run_benchmark`.

    Returns
    -------
    dict of str to Path
        Written files by name.
    """
    out_dir = Path(out_dir)
    try:
        run = json.loads((out_dir / "run.json").read_text(encoding="utf-8"))
        rows = read_csv(out_dir / "results.csv")
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(f"{out_dir}: not a finished benchmark folder ({exc})") from None
    cfg = dict(run["config"])
    cfg["studies"] = tuple(cfg["studies"])
    if cfg.get("target_frame") is not None:
        cfg["target_frame"] = tuple(cfg["target_frame"])
    now = _git_state() or "unknown"
    note = (f"This report was re-rendered from the stored `results.csv` by `zframe.bench.rewrite_report` "
            f"(report code at zframe git {now}); the numbers are those of the run.")
    return write_report(BenchConfig(**cfg), rows, out_dir, run["out"], run["started"], run["elapsed_s"],
                        run.get("versions"), note)


def write_report(config: BenchConfig, rows: Sequence[dict], out_dir: Path, out: str, started: str,
                 elapsed: float, versions: dict | None = None, note: str = "") -> dict[str, Path]:
    """Write the PNGs, ``report.md`` and ``report.html`` of a run into ``out_dir``.

    Parameters
    ----------
    config : BenchConfig
    rows : sequence of dict
    out_dir : Path
    out : str
        Output folder as given on the command line (for the reproduce command).
    started : str
        Start time of the run.
    elapsed : float
        Wall time of the trials, s.
    versions : dict, optional
        Software versions of the run (default: now).
    note : str
        Extra sentence for the introduction.

    Returns
    -------
    dict of str to Path
    """
    written: dict[str, Path] = {}
    doc, figures = build_report(config, rows, out, started, elapsed, versions, note)
    for name, png in figures.items():
        (out_dir / name).write_bytes(png)
        written[name] = out_dir / name
    (out_dir / "report.md").write_text(doc.markdown(), encoding="utf-8")
    (out_dir / "report.html").write_text(doc.html("zframe accuracy benchmark"), encoding="utf-8")
    written["report.md"] = out_dir / "report.md"
    written["report.html"] = out_dir / "report.html"
    return written
