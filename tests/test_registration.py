"""register_points / predict_tre / pivot_calibration / icp against independent
computations: known transforms with noise, an SVD-free optimiser, Monte Carlo."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from zframe.registration import icp, pivot_calibration, predict_tre, register_points
from zframe.transform import RigidTransform, rotation_error_deg


def _random_rigid(rng, max_deg=170.0, max_mm=100.0) -> RigidTransform:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return RigidTransform.from_rotvec_deg(axis * rng.uniform(5, max_deg),
                                          rng.uniform(-max_mm, max_mm, 3))


def _optimise_rigid(src, dst, weights=None, starts=8, seed=0):
    """Best proper rigid fit by nonlinear least squares over (rotvec, t), no SVD.

    Several random starts so the global minimum is found; returns (RigidTransform, cost).
    """
    w = np.ones(len(src)) if weights is None else np.asarray(weights, float)
    sw = np.sqrt(w)[:, None]
    rng = np.random.default_rng(seed)

    def resid(x):
        r = Rotation.from_rotvec(x[:3]).as_matrix()
        return (sw * (src @ r.T + x[3:] - dst)).ravel()

    best = None
    for _ in range(starts):
        x0 = np.r_[Rotation.random(random_state=rng.integers(1 << 31)).as_rotvec(),
                   dst.mean(0) - src.mean(0)]
        sol = least_squares(resid, x0, xtol=1e-15, ftol=1e-15, gtol=1e-15)
        if best is None or sol.cost < best.cost:
            best = sol
    t = RigidTransform(Rotation.from_rotvec(best.x[:3]).as_matrix(), best.x[3:])
    return t, 2 * best.cost


def _cost(t: RigidTransform, src, dst, weights=None):
    w = np.ones(len(src)) if weights is None else np.asarray(weights, float)
    return float(np.sum(w * np.sum((t.apply(src) - dst) ** 2, axis=1)))


# ------------------------------------------------------------------ register_points
def test_recovers_known_transform_exactly_without_noise():
    rng = np.random.default_rng(10)
    for _ in range(20):
        truth = _random_rigid(rng)
        src = rng.normal(size=(int(rng.integers(3, 12)), 3)) * 40
        fit = register_points(src, truth.apply(src))
        assert fit.transform.is_close(truth, tol_mm=1e-9, tol_deg=1e-9)
        assert fit.fre_mm < 1e-9
        assert np.linalg.det(fit.transform.rotation) == pytest.approx(1.0)


def test_recovers_known_transform_with_noise_and_matches_optimiser():
    rng = np.random.default_rng(11)
    truth = _random_rigid(rng)
    src = rng.uniform(-60, 60, size=(10, 3))
    dst = truth.apply(src) + rng.normal(scale=0.5, size=src.shape)
    fit = register_points(src, dst)
    # Close to the truth at the level the noise allows...
    assert np.linalg.norm(fit.transform.translation - truth.translation) < 1.0
    assert rotation_error_deg(fit.transform, truth) < 1.0
    # ...and exactly the least-squares optimum found without SVD.
    opt, opt_cost = _optimise_rigid(src, dst)
    assert _cost(fit.transform, src, dst) <= opt_cost * (1 + 1e-9) + 1e-12
    assert fit.transform.is_close(opt, tol_mm=1e-6, tol_deg=1e-6)
    # FRE definition: RMS of per-point distances (independent recomputation).
    m = fit.transform.matrix
    d = np.linalg.norm(np.c_[src, np.ones(10)] @ m.T[:, :3] - dst, axis=1)
    np.testing.assert_allclose(fit.residuals_mm, d, atol=1e-12)
    assert fit.fre_mm == pytest.approx(np.sqrt(np.mean(d**2)))


def test_weighted_fit_matches_weighted_optimiser_and_ignores_zero_weight_outlier():
    rng = np.random.default_rng(12)
    truth = _random_rigid(rng)
    src = rng.uniform(-50, 50, size=(8, 3))
    dst = truth.apply(src) + rng.normal(scale=0.3, size=src.shape)
    w = rng.uniform(0.2, 3.0, 8)
    fit = register_points(src, dst, weights=w)
    opt, opt_cost = _optimise_rigid(src, dst, weights=w)
    assert _cost(fit.transform, src, dst, w) <= opt_cost * (1 + 1e-9) + 1e-12
    assert fit.transform.is_close(opt, tol_mm=1e-6, tol_deg=1e-6)

    clean = truth.apply(src)
    clean[3] += [80, -40, 25]  # gross outlier, weight 0
    w0 = np.ones(8)
    w0[3] = 0
    fit0 = register_points(src, clean, weights=w0)
    assert fit0.transform.is_close(truth, tol_mm=1e-9, tol_deg=1e-9)
    assert fit0.residuals_mm[3] > 50  # the outlier's residual is still reported


def test_coplanar_points_give_the_proper_rotation():
    rng = np.random.default_rng(13)
    for _ in range(50):
        truth = _random_rigid(rng)
        n = int(rng.integers(3, 8))
        src = np.c_[rng.uniform(-50, 50, (n, 2)), np.zeros(n)]  # all in the plane z = 0
        fit = register_points(src, truth.apply(src))
        assert np.linalg.det(fit.transform.rotation) == pytest.approx(1.0)
        assert fit.transform.is_close(truth, tol_mm=1e-8, tol_deg=1e-8)
        # Off-plane points map correctly too: the rotation is fully determined.
        probe = np.array([[0, 0, 100.0], [20, -30, -60]])
        np.testing.assert_allclose(fit.transform.apply(probe), truth.apply(probe), atol=1e-7)


def test_mirrored_data_returns_best_proper_rotation_and_flags_it():
    rng = np.random.default_rng(14)
    src = rng.uniform(-50, 50, size=(7, 3))
    dst = _random_rigid(rng).apply(src * [-1, 1, 1])  # a reflection: LPS/RAS-style mix-up
    fit = register_points(src, dst)
    assert np.linalg.det(fit.transform.rotation) == pytest.approx(1.0)
    assert fit.reflection_corrected
    assert fit.fre_mm > 5  # no rigid transform fits mirrored data
    _, opt_cost = _optimise_rigid(src, dst, starts=16)
    assert _cost(fit.transform, src, dst) == pytest.approx(opt_cost, rel=1e-7)


def test_similarity_fit_recovers_scale():
    rng = np.random.default_rng(15)
    truth = _random_rigid(rng)
    src = rng.uniform(-50, 50, size=(6, 3))
    dst = truth.apply(1.7 * src)
    fit = register_points(src, dst, scale=True)
    assert fit.scale == pytest.approx(1.7, rel=1e-12)
    assert fit.transform.is_close(truth, tol_mm=1e-8, tol_deg=1e-8)
    np.testing.assert_allclose(fit.apply(src), dst, atol=1e-9)
    np.testing.assert_allclose(np.c_[src, np.ones(6)] @ fit.matrix.T[:, :3], dst, atol=1e-9)
    assert fit.fre_mm < 1e-9
    assert register_points(src, dst).scale == 1.0  # rigid unless asked


def test_names_are_attached():
    src = np.eye(3) * 10
    fit = register_points(src, src + 1, source_space="robot", target_space="ras")
    assert fit.transform.name == "robot_to_ras"


@pytest.mark.parametrize(
    "src, dst, kwargs, words",
    [
        (np.zeros((2, 3)), np.zeros((2, 3)), {}, "underdetermined.*2 point"),
        (np.c_[np.arange(5.0), 2 * np.arange(5.0), np.zeros(5)],
         np.c_[np.arange(5.0), 2 * np.arange(5.0), np.zeros(5)], {}, "underdetermined.*collinear"),
        (np.ones((4, 3)), np.ones((4, 3)), {}, "underdetermined.*coincident"),
        (np.eye(3), np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2.0]]), {},
         "target points are collinear"),
        (np.array([[np.nan, 0, 0], [1, 0, 0], [0, 1, 0]]), np.eye(3), {}, "NaN"),
        (np.eye(3), np.eye(4)[:, :3], {}, "same shape"),
        (np.eye(4)[:, :3], np.eye(4)[:, :3], {"weights": [1, 1, 0, 0]}, "underdetermined"),
        (np.eye(3), np.eye(3), {"weights": [1, -1, 1]}, "non-negative"),
    ],
)
def test_bad_input_raises_clear_value_error(src, dst, kwargs, words):
    with pytest.raises(ValueError, match=words):
        register_points(src, dst, **kwargs)


# ------------------------------------------------------------------ predict_tre
def _monte_carlo_tre(fiducials, targets, fle_rms_mm, trials, rng):
    truth = _random_rigid(rng)
    sigma = fle_rms_mm / np.sqrt(3)  # per-axis sigma of an isotropic error with this RMS
    tre2 = np.zeros(len(targets))
    fre2 = 0.0
    exact_fid = truth.apply(fiducials)
    exact_tgt = truth.apply(targets)
    for _ in range(trials):
        noisy = exact_fid + rng.normal(scale=sigma, size=fiducials.shape)
        fit = register_points(fiducials, noisy)
        tre2 += np.sum((fit.transform.apply(targets) - exact_tgt) ** 2, axis=1)
        fre2 += fit.fre_mm**2
    return np.sqrt(tre2 / trials), np.sqrt(fre2 / trials)


@pytest.mark.parametrize("seed, n_fid", [(20, 4), (21, 6), (22, 9)])
def test_tre_prediction_within_15_percent_of_monte_carlo(seed, n_fid):
    rng = np.random.default_rng(seed)
    # An anisotropic configuration (elongated), so the principal-axis terms matter.
    fiducials = rng.normal(size=(n_fid, 3)) * [60, 30, 10]
    targets = np.array([[0, 0, 0], [0, 0, 120], [150, 0, 0], [-40, 80, 60]]) + fiducials.mean(0)
    fle = 1.0
    pred = predict_tre(fiducials, targets, fle)
    mc_tre, mc_fre = _monte_carlo_tre(fiducials, targets, fle, 2500, rng)
    # The requirement is 15 %; the seeded runs agree to ~2 %, so hold it to 8 % (about
    # 5 Monte Carlo standard errors) to catch subtler formula mistakes too.
    np.testing.assert_allclose(pred.tre_rms_mm, mc_tre, rtol=0.08)
    assert pred.fre_rms_mm == pytest.approx(mc_fre, rel=0.08)
    # The distinguishing power of the test: the naive FLE/sqrt(N) is far off away from the
    # centroid, so a formula missing the d_k/f_k term would fail above.
    assert mc_tre[1] > 1.3 * fle / np.sqrt(n_fid)


def test_tre_prediction_shape_and_errors():
    fid = np.array([[0, 0, 0], [50, 0, 0], [0, 50, 0], [0, 0, 50.0]])
    pred = predict_tre(fid, [10, 10, 10], 0.5)
    assert pred.tre_rms_mm.shape == (1,)
    assert pred.n_fiducials == 4
    with pytest.raises(ValueError, match="collinear"):
        predict_tre(np.c_[np.arange(4.0), np.zeros(4), np.zeros(4)], [0, 0, 0], 1.0)
    with pytest.raises(ValueError, match="at least 3"):
        predict_tre(fid[:2], [0, 0, 0], 1.0)


# ------------------------------------------------------------------ pivot_calibration
def _pivot_poses(rng, tip, pivot, n, max_deg=30.0, noise_mm=0.0):
    poses = []
    for _ in range(n):
        rot = RigidTransform.from_rotvec_deg(rng.uniform(-1, 1, 3) * max_deg / np.sqrt(3) * 1.5)
        p = pivot - rot.rotation @ tip + rng.normal(scale=noise_mm, size=3)
        poses.append(RigidTransform(rot.rotation, p))
    return poses


def test_pivot_calibration_exact_and_noisy_against_direct_optimiser():
    rng = np.random.default_rng(30)
    tip, pivot = np.array([2.0, -1.5, 160.0]), np.array([-20.0, 35.0, -80.0])
    cal = pivot_calibration(_pivot_poses(rng, tip, pivot, 12))
    np.testing.assert_allclose(cal.tip_in_tool_mm, tip, atol=1e-8)
    np.testing.assert_allclose(cal.pivot_in_tracker_mm, pivot, atol=1e-8)
    assert cal.residual_rms_mm < 1e-8

    poses = _pivot_poses(rng, tip, pivot, 40, noise_mm=0.25)
    cal = pivot_calibration(poses)
    assert np.linalg.norm(cal.tip_in_tool_mm - tip) < 1.5
    assert np.linalg.norm(cal.pivot_in_tracker_mm - pivot) < 1.0

    # Independent: minimise sum_k |R_k tip + p_k - pivot|^2 numerically.
    def resid(x):
        return np.concatenate([t.apply(x[:3]) - x[3:] for t in poses])

    sol = least_squares(resid, np.zeros(6), xtol=1e-15, ftol=1e-15, gtol=1e-15)
    np.testing.assert_allclose(cal.tip_in_tool_mm, sol.x[:3], atol=1e-6)
    np.testing.assert_allclose(cal.pivot_in_tracker_mm, sol.x[3:], atol=1e-6)
    per_pose = np.linalg.norm(resid(sol.x).reshape(-1, 3), axis=1)
    np.testing.assert_allclose(cal.residuals_mm, per_pose, atol=1e-6)
    assert cal.residual_rms_mm == pytest.approx(np.sqrt(np.mean(per_pose**2)), rel=1e-6)
    assert 0.1 < cal.residual_rms_mm < 0.6  # of the order of the 0.25 mm/axis noise


def test_pivot_calibration_accepts_4x4_arrays():
    rng = np.random.default_rng(31)
    tip, pivot = np.array([0, 0, 100.0]), np.array([1.0, 2, 3])
    poses = _pivot_poses(rng, tip, pivot, 6)
    cal = pivot_calibration([p.matrix for p in poses])
    np.testing.assert_allclose(cal.tip_in_tool_mm, tip, atol=1e-8)
    assert cal.n_poses == 6


def test_pivot_calibration_rejects_degenerate_poses():
    tip, pivot = np.array([0, 0, 100.0]), np.zeros(3)
    same = [RigidTransform.from_rotvec_deg([10, 5, 0])] * 5
    same = [RigidTransform(t.rotation, pivot - t.rotation @ tip) for t in same]
    with pytest.raises(ValueError, match="degenerate"):
        pivot_calibration(same)
    one_axis = []
    for a in (0, 20, 40, 60):
        r = RigidTransform.from_rotvec_deg([0, 0, a]).rotation
        one_axis.append(RigidTransform(r, pivot - r @ tip))
    with pytest.raises(ValueError, match="two independent axes"):
        pivot_calibration(one_axis)
    with pytest.raises(ValueError, match="at least 3"):
        pivot_calibration(same[:2])


# ------------------------------------------------------------------ icp
def _surface(rng, n):
    xy = rng.uniform(-50, 50, (n, 2))
    z = 8 * np.sin(xy[:, 0] / 13) * np.cos(xy[:, 1] / 11) + 0.004 * xy[:, 0] * xy[:, 1]
    return np.c_[xy, z]


def test_icp_recovers_known_small_transform_on_sampled_surface():
    rng = np.random.default_rng(40)
    surface = _surface(rng, 8000)
    for _ in range(3):
        truth = RigidTransform.from_rotvec_deg(rng.normal(size=3) * 2, rng.normal(size=3))
        inner = surface[np.abs(surface[:, :2]).max(axis=1) < 40][:250]
        fit = icp(truth.inverse().apply(inner), surface)
        assert fit.converged
        assert fit.transform.is_close(truth, tol_mm=1e-6, tol_deg=1e-6)
        assert fit.rms_mm < 1e-6
        # RMS never increases for plain point-to-point ICP.
        assert np.all(np.diff(fit.rms_history_mm) <= 1e-12)


def test_icp_with_digitisation_noise_off_the_samples():
    """Digitised points lie on the true surface, not on its samples, with 0.1 mm noise."""
    rng = np.random.default_rng(41)
    dense = _surface(rng, 60000)  # ~0.4 mm sample spacing
    truth = RigidTransform.from_rotvec_deg([1.5, -2.0, 1.0], [1.0, 0.5, -1.2])
    digitised = _surface(rng, 400)
    digitised = digitised[np.abs(digitised[:, :2]).max(axis=1) < 40]
    measured = truth.inverse().apply(digitised) + rng.normal(scale=0.1, size=digitised.shape)
    fit = icp(measured, dense, max_correspondence_mm=5.0)
    assert fit.converged
    # Point-to-point ICP is limited by the sample spacing (~0.4 mm) plus noise: the bound
    # is about one spacing (seeds 41-48 give 0.08-0.37 mm, 0.03-0.27 deg).
    assert np.linalg.norm(fit.transform.translation - truth.translation) < 0.5
    assert rotation_error_deg(fit.transform, truth) < 0.4
    assert fit.rms_mm < 0.4


def test_icp_init_and_iteration_limit():
    rng = np.random.default_rng(42)
    surface = _surface(rng, 5000)
    truth = RigidTransform.from_rotvec_deg([0, 0, 25], [10, -5, 3])  # too far for identity
    src = truth.inverse().apply(surface[np.abs(surface[:, :2]).max(axis=1) < 35][:200])
    init = RigidTransform.from_rotvec_deg([0, 0, 23], [9, -4, 3], source="tracker",
                                          target="image")
    fit = icp(src, surface, init=init)
    assert fit.transform.is_close(truth, tol_mm=1e-6, tol_deg=1e-6)
    assert fit.transform.name == "tracker_to_image"
    short = icp(src, surface, init=init, max_iterations=1)
    assert not short.converged and short.n_iterations == 1
    assert short.rms_mm == pytest.approx(short.rms_history_mm[-1])


def test_icp_rejects_bad_input():
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        icp(np.zeros((5, 2)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="max_correspondence_mm"):
        icp(np.eye(3) * 100, np.eye(3), max_correspondence_mm=0.1)
