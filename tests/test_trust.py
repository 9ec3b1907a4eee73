"""Issue 23: trust the estimate. Each finding as a test on this repository's own phantom.

- A section of another shape than the nominal model's (here the tubes' fluid lumen is
  2.2 mm in radius where the model says 3 mm, as on the issue's scans: second-moment
  semi-axes about 2.2 mm) made every diagonal section off-shape; the frame's position
  along its z axis then rested on one diagonal centre, biased by air along the top of
  the tube, and the pose was reported ok with a bound it exceeded
  (:mod:`zframe.section_shape` measures the shape from the stack).
- A pose parameter resting on one or two centres, or one slice, is said so and its
  bound widened (:mod:`zframe.support`).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from zframe import phantom
from zframe.localization import localize
from zframe.section_shape import Section, off_shape, stack_shape
from zframe.support import PARAMETER_NAMES, pose_support, shape_bias_fraction

TARGET = np.array([0.0, 0.0, 100.0])
#: The issue's protocol: 0.625 mm pixels, 2.4 mm slices, 18 slices, anatomy (the
#: clinical scenario's thighs, vessels, shading, falloff).
ISSUE_PROTOCOL = dict(slice_thickness_mm=2.4, n_slices=18, pixel_spacing_mm=[0.625, 0.625], slab_offset_mm=-10.0)
#: A lumen narrower than the model's 3 mm (the sections' shape differs from the nominal one).
NARROW = dict(tube_radius_mm=2.2)
#: Air along the top of each diagonal over 40 mm of its length (crescent sections).
AIR_ALONG_DIAGONALS = dict(bubbles=[{"tube": t, "at": 0.5, "radius_mm": 1.5, "length_mm": 40.0}
                                    for t in ("P2", "P4", "P6")])


def _tre(loc, ph) -> float:
    return float(np.linalg.norm(loc.pose.apply(TARGET) - ph.frame_to_lps.apply(TARGET)))


def _frame_z_error(loc, ph) -> float:
    return float(ph.frame_to_lps.inverse().apply(loc.pose.apply(np.zeros(3)))[2])


def _diagonal_centres(loc) -> tuple[int, int]:
    obs, inl = loc.stages.observations, np.asarray(loc.stages.fit.inliers, bool)
    diag = np.array([loc.frame_model.tubes[int(t)].kind == "diagonal" for t in obs.tube]) & inl
    return int(diag.sum()), len(set(obs.slice_index[diag].tolist()))


def test_overconfident_pose_of_the_issue_is_gone():
    """Before: every diagonal section but one off-shape, the pose 0.61 mm off along
    frame z, resting on one diagonal centre in one slice, reported ok with a 95 % TRE
    bound of 0.51 mm that the true 0.72 mm exceeded. Now the clean diagonal sections
    are used: the pose is within its bound, and frame z is decided by many centres."""
    ph = phantom.render(phantom.load_scenario("clinical", **ISSUE_PROTOCOL, **NARROW, **AIR_ALONG_DIAGONALS), 1)
    loc = localize(ph.volume)
    if not loc.ok:  # refusing would be honest too; say why, so a refusal is a choice
        pytest.fail(f"refused: {loc.error}")
    n_diag, n_slices = _diagonal_centres(loc)
    assert n_diag >= 6 and n_slices >= 3, (n_diag, n_slices)
    assert _tre(loc, ph) <= loc.uncertainty.tre_95_mm, (_tre(loc, ph), loc.uncertainty.tre_95_mm)
    assert abs(_frame_z_error(loc, ph)) < 0.2


@pytest.mark.parametrize("seed", [0, 1])
def test_clean_diagonal_crossings_are_used_whatever_the_lumen(seed):
    """A narrower lumen than the model's: the stack's own clean sections set the shape,
    so the diagonals' sections are kept (before: 0-5 of about 40 kept)."""
    ph = phantom.render(phantom.load_scenario("clinical", **ISSUE_PROTOCOL, **NARROW), seed)
    loc = localize(ph.volume)
    assert loc.ok, loc.error
    n_diag, n_slices = _diagonal_centres(loc)
    assert n_diag >= 30 and n_slices >= 10, (n_diag, n_slices)
    assert _tre(loc, ph) <= loc.uncertainty.tre_95_mm


def _sections(along_scale=1.0, n_par=12, n_diag=12, r=2.2, blur=0.3, profile_var=0.9, tan2=1.0):
    """Synthetic clean sections following the model, the last diagonal scaled along."""
    out = []
    c = (r**2 / 4 + blur) * np.eye(2)
    for i in range(n_par):
        out.append(Section(i, 0, c.copy(), np.array([1.0, 0.0]), 0.0, 3.0))
    d = np.array([np.cos(0.3), np.sin(0.3)])
    q = r**2 / 4 + profile_var
    for i in range(n_diag):
        m = c + q * tan2 * np.outer(d, d)
        if i == n_diag - 1:
            m = m + (along_scale - 1.0) * float(d @ m @ d) * np.outer(d, d)
        out.append(Section(i, 1, m, d, tan2, 3.0))
    return out


def test_stack_shape_is_measured_not_assumed():
    """The model radius is 3 mm, the sections are of a 2.2 mm lumen with a wide slice
    profile: the stack's C and Q are what the sections show, not the nominal ones, and
    a clean section is on-shape."""
    secs = _sections()
    model = stack_shape(secs, thickness_mm=2.4)
    assert np.allclose(model.c, (2.2**2 / 4 + 0.3) * np.eye(2), atol=1e-9)
    assert model.q == pytest.approx(2.2**2 / 4 + 0.9)
    assert model.q_prior == pytest.approx(3.0**2 / 4 + 2.4**2 / 12)
    bad, _ = off_shape(secs, 2.4, 1.33)
    assert bad == {}


@pytest.mark.parametrize("scale, flagged", [(1.2, False), (0.6, True), (1.6, True)])
def test_a_section_unlike_the_stacks_own_is_off_shape(scale, flagged):
    """Cut (shorter) or merged (longer) against the stack's own diagonal sections."""
    bad, _ = off_shape(_sections(along_scale=scale), 2.4, 1.33)
    assert (bad == {11: {1}}) == flagged, bad


def test_few_sections_lean_on_the_nominal_prior():
    """One diagonal section alone cannot redefine the shape: the prior votes too."""
    model = stack_shape(_sections(n_diag=1), 2.4)
    assert model.n_q == 1
    assert min(model.q_prior, 2.2**2 / 4 + 0.9) <= model.q <= max(model.q_prior, 2.2**2 / 4 + 0.9)


# ---------------------------------------------------------------------- support
#: The paper protocol with fluid in the diagonals over 9 mm of their length only: their
#: crossings show in one or two slices, cut at the fluid's ends.
FEW_DIAGONAL_CROSSINGS = dict(tube_limits_mm={t: [38.0, 47.0] for t in ("P2", "P4", "P6")}, **ISSUE_PROTOCOL)


def test_a_parameter_resting_on_one_centre_is_said_and_its_bound_widened():
    """Before: TRE 0.116 mm against a 95 % bound of 0.082 mm, reported ok without a
    word. Now the result says that frame z rests on about 2 centres, and the widened
    bound covers the error."""
    ph = phantom.render(phantom.load_scenario("paper", **FEW_DIAGONAL_CROSSINGS), 10)
    loc = localize(ph.volume)
    if loc.ok:
        said = [w for w in loc.warnings if "position along frame z rests on" in w]
        assert said and "scan more slices through the diagonal tubes" in said[0], loc.warnings
        assert _tre(loc, ph) <= loc.uncertainty.tre_95_mm, (_tre(loc, ph), loc.uncertainty.tre_95_mm)
        sup = loc.uncertainty.to_dict()["support"]
        z = sup["parameters"][PARAMETER_NAMES.index("position along frame z")]
        assert z["thin"] and z["centres"] < 3 and sup["systematic_sd_mm"] > 0
        json.dumps(loc.uncertainty.to_dict())
    else:
        assert "frame z" in loc.error or "bound" in loc.error, loc.error


def test_a_well_supported_pose_is_not_widened():
    ph = phantom.render("paper", 0)
    loc = localize(ph.volume)
    assert loc.ok
    sup = loc.uncertainty.support
    assert not sup.thin and sup.systematic_sd_mm == 0
    assert not [w for w in loc.warnings if "rests on" in w]
    z = sup.parameters[PARAMETER_NAMES.index("position along frame z")]
    assert z.centres >= 3 and set(z.tubes) <= {"P2", "P4", "P6"} | {"P1", "P3", "P5", "P7"}
    # The frame z position is decided by the diagonals: they carry most of its variance.
    assert {"P2", "P4", "P6"} & set(z.tubes)
    assert loc.uncertainty.at_target([0, 0, 50]).support is sup


def test_support_counts_one_centre_as_one():
    """Drop every diagonal centre but one: frame z rests on that one centre."""
    ph = phantom.render("paper", 0)
    loc = localize(ph.volume)
    obs = loc.stages.observations.select(np.asarray(loc.stages.fit.inliers, bool))
    diag = np.flatnonzero([loc.frame_model.tubes[int(t)].kind == "diagonal" for t in obs.tube])
    keep = np.ones(len(obs), bool)
    keep[diag[1:]] = False
    sup = pose_support(loc.frame_model, obs.select(keep), loc.pose)
    z = sup.parameters[PARAMETER_NAMES.index("position along frame z")]
    assert z.centres == pytest.approx(1.0, abs=0.05) and z.slices == pytest.approx(1.0, abs=0.05)
    assert z.thin


#: Trials 16 and 22 of the bench's "few diagonal crossings" condition (``python
#: benchmarks/uncertainty_before_after.py after OUT --only "few diagonal crossings"
#: --seed 1``): the clinical anatomy at the issue's protocol, the diagonals filled over
#: 38-47 mm of their length only, so that each shows in 2-3 slices, their sections cut
#: at the fill's ends or by its air pocket.
FEW_CROSSINGS_CLINICAL = dict(tube_limits_mm={t: [38.0, 47.0] for t in ("P2", "P4", "P6")}, **ISSUE_PROTOCOL)


def _few_crossings(seed):
    ph = phantom.render(phantom.load_scenario("clinical", **FEW_CROSSINGS_CLINICAL), seed)
    loc = localize(ph.volume, ph.frame, method="multi-slice", robust=True, centre_method="flip")
    assert loc.ok, loc.error  # the bound must not become the reason to refuse these
    return (*_tre_at_centre_target(loc, ph), loc)


def _said_partly_checked(loc) -> None:
    sup = loc.uncertainty.support
    assert not sup.thin and 0 < sup.weight < 1 and sup.systematic_sd_mm > 0
    said = [w for w in loc.warnings if "rests on only" in w]
    assert said and "independent centres in" in said[0], loc.warnings


def test_a_parameter_on_a_few_centres_more_than_two_is_still_widened():
    """Before: the frame z position rested on 3.5 centres (three diagonal sections, whose
    noise was pooled with the parallel tubes') in 2.9 slices, more than the 3 that made
    it "thin", so nothing was widened: 0.59 mm off along frame z, true TRE 0.722 mm
    against a 95 % bound of 0.671 mm. Now such a parameter gets a share of the systematic
    widening (:attr:`zframe.support.ParameterSupport.weight`), and the bound covers it."""
    tre, bound, loc = _few_crossings(56962057)
    assert tre == pytest.approx(0.722, abs=0.01)  # the same pose as before: only its bound changed
    assert tre <= bound < 5.0, (tre, bound)  # covered, and within the verdict's limit (max_tre_95_mm)
    _said_partly_checked(loc)


def test_a_tilt_on_two_diagonal_tubes_sharing_an_error_is_widened():
    """Before: the rotation about frame y rested on 3.6 centres of P2 and P6 (P2's three
    sections all 1.2-1.7 mm off along the tube, P6's two 0.6-0.9 mm: air over most of a
    9 mm fill), nothing was widened, and the pose was 1.5 deg off: true TRE 2.63 mm
    against a bound of 1.51 mm (1.75x). Now the bound is widened, the systematic error
    taken shared by each diagonal tube's sections (that moves the target more here),
    and the error is within 1.25x of it. Not within it: a bias of 1.4 mm shared by a
    tube's sections is beyond what the shape check's tolerance allows a section
    (:func:`zframe.support.shape_bias_fraction`, 13 % of its semi-axis, about 0.6 mm
    along a diagonal)."""
    tre, bound, loc = _few_crossings(58044538)
    assert tre == pytest.approx(2.634, abs=0.01)
    assert tre <= 1.25 * bound and bound < 5.0, (tre, bound)
    _said_partly_checked(loc)
    assert "shared by each diagonal tube" in loc.uncertainty.support.source


def _tre_at_centre_target(loc, ph, distance_mm: float = 100.0) -> tuple[float, float]:
    """True TRE and the 95 % bound at ``distance_mm`` along frame +z from the frame centre
    (the bench's target), mm."""
    target = np.asarray(ph.frame.centre, float) + [0.0, 0.0, distance_mm]
    tre = float(np.linalg.norm(loc.pose.apply(target) - ph.frame_to_lps.apply(target)))
    return tre, float(loc.uncertainty.at_target(target).tre_95_mm)


def test_shape_bias_fraction():
    assert shape_bias_fraction(1.0) == 0.0
    assert 0.13 < shape_bias_fraction(1.33) < 0.14


# ---------------------------------------------------------------------- phantom conditions
def _square(**kw):
    """A noise-free paper phantom with the frame square to the slices (tubes along the
    slice normal or at 45 deg to it), kw overriding."""
    return phantom.load_scenario("paper", snr=None, max_tilt_deg=0.0, inplane_rotation_deg=[0.0, 0.0],
                                 offset_mm=[0.0, 0.0, 0.0], **kw)


def _tube_sum(ph, tube: str, half_mm: float = 6.0) -> np.ndarray:
    """Per slice: the fluid area (mm^2) around a tube's crossing (signal 1000, no noise)."""
    lps, rc = ph.crossings()
    t = ph.frame.tube_names.index(tube)
    sr, sc = ph.volume.pixel_spacing_mm
    out = []
    for k in range(ph.volume.shape[0]):
        r, c = rc[k, t]
        hr, hc = int(half_mm / sr), int(half_mm / sc)
        win = ph.volume.voxels[k, int(r) - hr:int(r) + hr + 1, int(c) - hc:int(c) + hc + 1]
        out.append(float(win.sum()) * sr * sc / 1000.0)
    return np.array(out)


@pytest.mark.parametrize("height", [-1.5, 0.0, 1.0, 2.5])
def test_fluid_level_cuts_a_section_by_its_chord(height):
    """A parallel tube (along the slice normal) filled up to ``height`` mm above its
    axis: each section is the disc below that chord, area r^2 acos(-h/r) + h sqrt(r^2 - h^2)."""
    full = phantom.render(_square(), 0)
    cut = phantom.render(_square(fluid_level_mm={"P1": height}), 0)
    r = 3.0
    want = (r * r * np.arccos(-height / r) + height * np.sqrt(r * r - height * height)) / (np.pi * r * r)
    ratio = _tube_sum(cut, "P1") / _tube_sum(full, "P1")
    assert np.allclose(ratio, want, atol=0.01), (ratio, want)


def test_fluid_level_in_a_tilted_tube_ends_the_fill_along_its_length():
    """In a diagonal (45 deg to the horizontal level plane here) the level leaves fluid
    in part of the slices only: the fill ends partway along the tube."""
    full = phantom.render(_square(), 0)
    cut = phantom.render(_square(fluid_level_mm={"P2": 0.0}), 0)
    a, b = _tube_sum(full, "P2"), _tube_sum(cut, "P2")
    assert (b < 0.05 * a).any() and (b > 0.9 * a).any(), (a, b)


@pytest.mark.parametrize("profile, edge", [("trapezoid", 1.0), ("sinc", 0.8), ("gaussian", 1.5)])
def test_slice_profiles_symmetric_and_normalised(profile, edge):
    from zframe.phantom.slab import profile_samples

    s, w = profile_samples(_square(slice_profile=profile, profile_edge_mm=edge), 16)
    assert np.isclose(w.sum(), 1.0) and np.allclose(w, w[::-1]) and np.allclose(s, -s[::-1]) and (w >= 0).all()
    inside = np.abs(s) < 1.5  # the 3 mm slab
    assert 0.5 < w[inside].sum() < 1.0  # every such profile reaches past the slab


def test_anisotropic_psf_and_ringing():
    """psf_fwhm_row_mm blurs down the rows only; kspace_fraction rings (Gibbs overshoot)."""
    from zframe.phantom.imaging import _blur, _truncate_kspace

    img = np.zeros((1, 65, 65), np.float32)
    img[0, 32, 32] = 1.0
    _blur(img, 0.0, (0.5, 0.5), row_fwhm_mm=2.0)
    rows = np.arange(65) - 32
    var_r = float((img[0].sum(1) * rows**2).sum())
    var_c = float((img[0].sum(0) * rows**2).sum())
    assert var_r == pytest.approx((2.0 / 2.3548 / 0.5) ** 2, rel=0.02) and var_c < 1e-6
    step = np.zeros((1, 64, 64), np.float32)
    step[0, 16:48, 16:48] = 1.0
    _truncate_kspace(step, 0.5)
    assert step.max() > 1.05 and step.min() < -0.03


# ---------------------------------------------------------------------- motion test
def test_a_move_seen_through_one_tube_is_named_in_the_refusal():
    """A still frame whose diagonals hold fluid over 9 mm only: the sections near one
    fill's end make slices 2-11 and 12-17 want poses 0.28 mm / 0.29 deg apart. Without
    tube P6 no move is found, but the other tubes alone do not decide every pose
    parameter (z rests on few diagonal centres), so it may be motion: still refused,
    and the result now names P6 and what to check (before: "the frame moved" alone).
    That was the classical F test's alarm; the shipped test (its null from the measured
    error model) calls this still frame still."""
    from zframe.consistency import ConsistencyParams
    from zframe.pipeline import LocalizeParams

    ph = phantom.render(phantom.load_scenario("paper", **FEW_DIAGONAL_CROSSINGS), 6)
    # The test as it was (the classical F test, any pull of 0.05 mm harmful) found the split; the shipped
    # test, whose null holds the errors a tube's centres share, finds none: a still frame.
    classical = LocalizeParams(consistency=ConsistencyParams(error_model=False, harm_confidence=None))
    loc = localize(ph.volume, params=classical)
    if loc.ok:
        assert _tre(loc, ph) <= loc.uncertainty.tre_95_mm
    else:
        assert "moved between slices 11 and 12" in loc.error
    said = [w for w in loc.warnings if "without tube P6's centres no move is found" in w]
    assert said and "check that P6 is filled" in said[0] and "scan more slices" in said[0], loc.warnings
    shipped = localize(ph.volume)
    assert not any("want different poses" in w for w in shipped.warnings), shipped.warnings
    assert shipped.motion is None or not shipped.motion.moved
    if shipped.ok:
        assert _tre(shipped, ph) <= shipped.uncertainty.tre_95_mm


def test_a_move_made_by_one_tube_alone_is_not_motion():
    """Unit: a still frame's centres with one tube's centres shifted after slice 3 (a
    fill ending there): the motion test finds a move; leaving that tube out (with at
    most one other) leaves no significant split while the rest still decide every
    parameter, so it is not motion, and the note names it."""
    from zframe.consistency import detect_motion
    from zframe.motion_evidence import confirm_motion

    ph = phantom.render(phantom.load_scenario("paper", snr=None), 0)
    loc = localize(ph.volume)
    obs = loc.stages.observations.select(np.asarray(loc.stages.fit.inliers, bool))
    t = loc.frame_model.tube_names.index("P4")
    shift = np.where(((obs.tube == t) & (obs.slice_index >= 4))[:, None], 0.6 * obs.u_dir, 0.0)
    rng = np.random.default_rng(0)
    noisy = obs.centre_lps + 0.02 * (rng.standard_normal((len(obs), 1)) * obs.u_dir
                                     + rng.standard_normal((len(obs), 1)) * obs.v_dir)
    import dataclasses as dc

    from zframe.consistency import ConsistencyParams

    biased = dc.replace(obs, centre_lps=noisy + shift)
    # The test as it was (the classical F test, any pull harmful) calls it a move; leaving P4
    # out clears it.
    classical = ConsistencyParams(error_model=False, harm_confidence=None)
    motion = detect_motion(loc.frame_model, biased, loc.pose, classical)
    assert motion.moved, motion.describe()
    kept, note = confirm_motion(loc.frame_model, biased, loc.pose, motion, classical)
    assert not kept.moved and "only through tube" in note and "P4" in note.split("centres")[0], note
    # The shipped test (its null from the split fit's measured error model, the pull
    # judged against the pose's own uncertainty) with the same confirmation: not motion.
    shipped = detect_motion(loc.frame_model, biased, loc.pose)
    kept, note = confirm_motion(loc.frame_model, biased, loc.pose, shipped)
    assert not kept.moved, (shipped.describe(), note)


def test_a_real_move_survives_leaving_any_tube_out():
    """The frame moved by 1 mm between slices 3 and 4 (two renders, one scan): every
    tube shows it, so it stays a move (refused, or the larger group's pose)."""
    import dataclasses as dc

    from zframe.geometry import load_frame
    from zframe.motion_evidence import confirm_motion
    from zframe.transform import RigidTransform

    sc = phantom.load_scenario("paper")
    a = phantom.render(sc, 2)
    second = RigidTransform.from_rotvec_deg([0.0, 0.0, 0.5], [1.0, 0.0, 0.0]) @ a.frame_to_lps
    centre = np.asarray(load_frame(sc.frame).centre)
    offset = float((a.frame_to_lps.apply(centre) - second.apply(centre)) @ a.volume.normal)
    b = phantom.render(sc.replace(frame_to_lps=tuple(map(tuple, second.matrix)), slab_offset_mm=offset), 3)
    vol = dc.replace(a.volume, voxels=np.concatenate([a.volume.voxels[:4], b.volume.voxels[4:]]))
    loc = localize(vol)
    said = any("want different poses" in w for w in loc.warnings)
    assert (not loc.ok and "moved" in loc.error) or said, (loc.error, loc.warnings)
    assert not any("only through tube" in w for w in loc.warnings)
    plain = localize(vol, robust=False)
    if plain.motion is not None and plain.motion.moved:
        obs = plain.stages.observations.select(np.asarray(plain.stages.fit.inliers, bool))
        kept, note = confirm_motion(plain.frame_model, obs, plain.pose, plain.motion)
        assert kept.moved and note == ""


def _still_with_a_biased_end_slice(rng, n_slices=13, shift_mm=0.2, noise_mm=0.05):
    """Synthetic centres of a still frame (z001) whose first slice's centres all share one
    in-plane error (a tube end or an air pocket biasing that slice's sections the same
    way, as on the issue-23 clinical scans: 0.1-0.25 mm there, noise-free)."""
    import dataclasses as dc

    from synthetic_obs import crossing_observations

    from zframe.geometry import load_frame
    from zframe.transform import RigidTransform

    frame = load_frame("z001")
    truth = RigidTransform.from_euler_deg("xyz", [4.0, -6.0, 25.0], [3.0, -2.0, 1.5], intrinsic=False)
    planes = np.linspace(-12.0, 12.0, n_slices)
    obs = crossing_observations(frame, truth, planes, noise_mm, rng)
    first = obs.slice_index == obs.slice_index.min()
    ang = rng.uniform(0.0, 2.0 * np.pi)
    shift = shift_mm * (np.cos(ang) * obs.u_dir + np.sin(ang) * obs.v_dir)
    return frame, truth, dc.replace(obs, centre_lps=obs.centre_lps + np.where(first[:, None], shift, 0.0))


@pytest.mark.slow  # a Monte Carlo study (30 frames, 5 s): .ci/run's slow step runs it
def test_an_end_slice_with_an_error_of_its_own_is_covered_and_not_called_motion():
    """Issue 23: one slice whose centres share an error (no residual shows it as such:
    the pose tilts to meet it). The bound held in about 2/3 of such frames and the motion
    test called about 3/4 of them moved; the slice jackknife (zframe.uncertainty) and the
    error-model null with the pull judged against the pose's own uncertainty
    (zframe.consistency) keep the coverage and call them still."""
    from zframe.consistency import ConsistencyParams, detect_motion
    from zframe.robust import plain_fit
    from zframe.solving import MultiSlice
    from zframe.uncertainty import pose_uncertainty

    rng = np.random.default_rng(11)
    target = np.array([0.0, 0.0, 100.0])
    old_motion = ConsistencyParams(error_model=False, harm_confidence=None)
    n, covered, covered_old, alarms, alarms_old = 30, 0, 0, 0, 0
    for _ in range(n):
        frame, truth, obs = _still_with_a_biased_end_slice(rng)
        fit = plain_fit(MultiSlice, frame, obs, truth)
        err = np.linalg.norm(fit.pose.apply(target) - truth.apply(target))
        covered += err <= pose_uncertainty(frame, obs, fit.pose, fit.inliers, target).tre_95_mm
        covered_old += err <= pose_uncertainty(frame, obs, fit.pose, fit.inliers, target,
                                               slice_jackknife=False).tre_95_mm
        alarms += detect_motion(frame, obs, fit.pose).moved
        alarms_old += detect_motion(frame, obs, fit.pose, old_motion).moved
    assert covered >= 0.93 * n and covered_old <= 0.8 * n, (covered, covered_old)
    assert alarms <= 1 and alarms_old >= 0.5 * n, (alarms, alarms_old)


@pytest.mark.slow  # a Monte Carlo study (20 frames, 5 s): .ci/run's slow step runs it
def test_a_move_of_the_frame_is_still_found():
    """Recall of the shipped motion test on synthetic centres (13 slices, 0.05 mm noise):
    the frame moved 0.5 mm after the 7th slice."""
    import dataclasses as dc

    from synthetic_obs import crossing_observations

    from zframe.consistency import detect_motion
    from zframe.geometry import load_frame
    from zframe.robust import plain_fit
    from zframe.solving import MultiSlice
    from zframe.transform import RigidTransform

    frame = load_frame("z001")
    truth = RigidTransform.from_euler_deg("xyz", [4.0, -6.0, 25.0], [3.0, -2.0, 1.5], intrinsic=False)
    moved = RigidTransform.from_rotvec_deg([0.0, 0.0, 0.0], [0.5, 0.0, 0.0]) @ truth
    planes = np.linspace(-12.0, 12.0, 13)
    rng = np.random.default_rng(7)
    found = 0
    for _ in range(20):
        a = crossing_observations(frame, truth, planes, 0.05, rng)
        b = crossing_observations(frame, moved, planes, 0.05, rng)
        late = a.slice_index > np.unique(a.slice_index)[6]
        late_b = b.slice_index > np.unique(b.slice_index)[6]
        obs = dc.replace(a, centre_lps=a.centre_lps.copy())
        obs.centre_lps[late] = b.centre_lps[late_b]  # the same crossings, the frame moved
        fit = plain_fit(MultiSlice, frame, obs, truth)
        found += detect_motion(frame, obs, fit.pose).moved
    assert found >= 18, found
