"""Pose solvers on synthetic observations with known truth (no images involved)."""

from __future__ import annotations

import numpy as np
import pytest

from zframe.geometry import load_frame
from zframe.solving import Observations, solve, solve_single_image
from zframe.transform import RigidTransform, rotation_error_deg

FRAME = load_frame("z001")


def _observations(pose: RigidTransform, z_planes_lps, noise_mm=0.0, seed=0) -> Observations:
    """Exact crossings of the posed tubes with axial planes, plus in-plane noise."""
    rng = np.random.default_rng(seed)
    rows = []
    u, v, n = np.eye(3)
    for k, z in enumerate(z_planes_lps):
        for t in range(7):
            p = pose.apply(FRAME.starts[t])
            d = pose.apply_vector(FRAME.directions[t])
            x = p + d * ((z - p[2]) / d[2])
            x = x + noise_mm * (rng.normal() * u + rng.normal() * v)
            rows.append((k, t, x, [0.0, 0.0, z]))
    m = len(rows)
    return Observations(
        np.array([r[0] for r in rows]), np.array([r[1] for r in rows]),
        np.array([r[2] for r in rows]), np.array([r[3] for r in rows]),
        np.tile(u, (m, 1)), np.tile(v, (m, 1)),
    )


TRUTH = RigidTransform.from_euler_deg("xyz", [4.0, -6.0, 25.0], [3.0, -2.0, 1.5], intrinsic=False)
PLANES = np.arange(-9.0, 10.0, 3.0)


@pytest.mark.parametrize("method", ["multi-slice", "line-fit", "single-image"])
def test_exact_observations_give_exact_pose(method):
    obs = _observations(TRUTH, PLANES)
    pose = solve(FRAME, obs, method).pose
    # single-image reads heights from in-plane ratios, exact only for slices normal to
    # the tubes, so it keeps a small bias on a tilted frame; the others are exact.
    tol_mm, tol_deg = (0.3, 0.3) if method == "single-image" else (1e-6, 1e-6)
    assert np.linalg.norm(pose.translation - TRUTH.translation) < tol_mm
    assert rotation_error_deg(pose, TRUTH) < tol_deg


def test_single_image_exact_when_slices_are_normal_to_the_tubes():
    upright = RigidTransform.from_euler_deg("xyz", [0.0, 0.0, 30.0], [1.0, 2.0, 3.0], intrinsic=False)
    result = solve_single_image(FRAME, _observations(upright, PLANES))
    assert len(result.per_slice) == len(PLANES)
    assert upright.is_close(result.pose, tol_mm=1e-9, tol_deg=1e-7)


def test_multi_slice_rejects_a_mislabelled_slice_that_throws_line_fit():
    obs = _observations(TRUTH, PLANES, noise_mm=0.02, seed=3)
    bad = obs.slice_index == 2
    tubes = obs.tube.copy()
    tubes[bad] = np.roll(tubes[bad], 2)  # slice 2 labelled wrongly (a matcher failure)
    obs_bad = obs.with_tubes(tubes)
    ms = solve(FRAME, obs_bad, "multi-slice")
    assert np.linalg.norm(ms.pose.translation - TRUTH.translation) < 0.05
    assert rotation_error_deg(ms.pose, TRUTH) < 0.1
    assert not ms.inliers[bad].all() and ms.inliers[~bad].all()
    lf = solve(FRAME, obs_bad, "line-fit")  # the paper's method has no outlier handling
    assert np.linalg.norm(lf.pose.translation - TRUTH.translation) > 0.5


def test_noise_averages_down_with_more_slices():
    errs = {}
    for n in (3, 9):
        planes = np.linspace(-12.0, 12.0, n)
        e = [np.linalg.norm(solve(FRAME, _observations(TRUTH, planes, 0.05, s)).pose.translation - TRUTH.translation)
             for s in range(20)]
        errs[n] = float(np.mean(e))
    assert errs[9] < 0.8 * errs[3], errs
