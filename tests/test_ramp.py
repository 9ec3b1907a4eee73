"""Issue 23: a frame that moves while a series is acquired is refused, not reported ok
with a pose off by more than its own bound.

A ramp of the frame during a sequential series displaces every slice's centres
together, slice after slice (a shear along the slab, partly a tilt): issue 23's error
model, whose per-tube drift along the slab is a free random effect per tube, absorbed it
as systematic error and widened the bound instead of refusing. The slices-move-together
alternative of :func:`zframe.consistency.detect_motion` tests that pattern against the
same error model (one tube's fill or section shape displaces that tube, a move every
tube alike), and must survive leaving out any one slice (a slice whose sections share
an error of their own is covered by the pose's slice jackknife, not called motion).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from synthetic_obs import crossing_observations

from zframe import phantom
from zframe.consistency import ConsistencyParams, detect_motion
from zframe.geometry import load_frame
from zframe.localization import localize
from zframe.robust import plain_fit
from zframe.solving import MultiSlice, Observations
from zframe.transform import RigidTransform

TRUTH = RigidTransform.from_euler_deg("xyz", [4.0, -6.0, 25.0], [3.0, -2.0, 1.5], intrinsic=False)
PLANES = np.linspace(-12.0, 12.0, 9)
#: Issue 23's motion test (the error-model null and the harm rule, without this alternative).
ISSUE23 = ConsistencyParams(slice_shift=False)


def _ramp_observations(frame, shift_mm, rng, noise_mm=0.05, rotate_deg=(0.0, 0.0, 0.0)) -> Observations:
    """Centres of slices acquired in z order while the frame moved steadily: slice k sees
    the frame shifted by ``shift_mm * k / (K - 1)`` (LPS mm) and turned by as much of
    ``rotate_deg`` about its start's centre."""
    rows = []
    for k, z in enumerate(PLANES):
        f = k / (len(PLANES) - 1)
        move = RigidTransform.from_rotvec_deg(f * np.asarray(rotate_deg, float), f * np.asarray(shift_mm, float))
        one = crossing_observations(frame, move @ TRUTH, [z], noise_mm, rng)
        rows.append(dataclasses.replace(one, slice_index=np.full(len(one), k)))
    return Observations(*(np.concatenate([getattr(o, f.name) for o in rows])
                          for f in dataclasses.fields(Observations) if f.name != "candidate"))


@pytest.mark.parametrize("shift", [(0.5, 0.5, 0.0), (0.35, 0.0, 0.0), (0.0, 0.5, 0.0)])
def test_a_frame_moving_through_the_series_is_motion(shift):
    """A steady 0.35-0.7 mm in-plane ramp over 9 slices (0.05 mm noise): every slice's
    centres displaced together. Issue 23's test calls it still (its per-tube drift
    absorbs it); the shipped test finds it, as a drift, and refuses to keep a group."""
    frame = load_frame("z001")
    rng = np.random.default_rng(3)
    found = found_before = 0
    for _ in range(3):
        obs = _ramp_observations(frame, shift, rng)
        fit = plain_fit(MultiSlice, frame, obs, TRUTH)
        m = detect_motion(frame, obs, fit.pose)
        found += m.moved and m.kind == "drift"
        found_before += detect_motion(frame, obs, fit.pose, ISSUE23).moved
    assert found == 3 and found_before == 0, (found, found_before)


def test_one_tube_drifting_along_the_slab_is_not_motion():
    """A still frame whose one tube's centres drift 0.4 mm across the slab (a fill or
    shading that changes along it), or whose every tube drifts its own random way: no
    coherent move of the slices, so no drift."""
    frame = load_frame("z001")
    rng = np.random.default_rng(5)
    alarms = 0
    for trial in range(10):
        obs = crossing_observations(frame, TRUTH, PLANES, 0.05, rng)
        pos = obs.plane_point_lps[:, 2]
        frac = (pos - pos.min()) / np.ptp(pos)
        if trial < 5:
            slope = np.zeros((len(frame.tubes), 2))
            slope[trial % len(frame.tubes)] = rng.normal(size=2) * 0.4 / np.sqrt(2)
        else:
            slope = rng.normal(size=(len(frame.tubes), 2)) * 0.15
        d = slope[obs.tube] * frac[:, None]
        obs = dataclasses.replace(obs, centre_lps=obs.centre_lps + d[:, :1] * obs.u_dir + d[:, 1:] * obs.v_dir)
        fit = plain_fit(MultiSlice, frame, obs, TRUTH)
        alarms += detect_motion(frame, obs, fit.pose).moved
    assert alarms == 0, alarms


def test_a_frame_moving_during_a_rendered_series_is_refused_naming_the_slices():
    """Seven images of the `paper` slab, acquired in slice order while the frame ramps
    0.7 mm / 0.7 mm in-plane and 0.5 deg about the normal (the tracking study's ramp at
    half speed): on main it was called ok (issue 23's error model took the drift for a
    systematic error of the tubes). Now refused, naming the slices and what would decide."""
    from zframe.phantom.trajectory import render_trajectory
    from zframe.tracking.images import SliceGeometry, TrackedImage, window_volume

    tp = render_trajectory("paper", [{"kind": "ramp", "images": 7, "shift_mm": [0.7, 0.7, 0.0],
                                      "rotate_deg": [0.0, 0.0, 0.5]}], seed=1)
    ims = [TrackedImage(i, None, im.volume.voxels[0],
                        SliceGeometry(im.volume.origins_lps[0], im.volume.row_dir, im.volume.col_dir,
                                      im.volume.pixel_spacing_mm, im.volume.slice_thickness_mm))
           for i, im in enumerate(tp.images)]
    vol, _ = window_volume(ims)
    loc = localize(vol, frame=tp.scenario.frame)
    assert not loc.ok, (loc.warnings, loc.uncertainty)
    assert "displaced together" in loc.error and "zframe track" in loc.error and "slices" in loc.error, loc.error
    assert loc.motion is not None and loc.motion.kind == "drift"
    # A drift leaves no still group to choose: the advice is a still rescan, never --slices.
    assert "moved while the series was acquired" in loc.error and "--slices" not in loc.error, loc.error
    from zframe.qa import motion_words

    assert motion_words(loc).startswith("the frame moved while the series was acquired"), motion_words(loc)


def test_a_still_clinical_look_scan_is_not_called_moving():
    """The guard on the other side (passes before and after): a still clinical-look scan
    of issue 23's protocol (0.625 mm pixels, 2.4 mm slices, 18 slices, anatomy) is not
    called moving, by the step splits or by the slices-move-together test."""
    from test_trust import ISSUE_PROTOCOL

    ph = phantom.render(phantom.load_scenario("clinical", **ISSUE_PROTOCOL), 2)
    loc = localize(ph.volume)
    assert loc.ok, loc.error
    assert loc.motion is not None and not loc.motion.moved, loc.motion.describe()
    assert not any("want different poses" in w or "displaced together" in w for w in loc.warnings), loc.warnings
