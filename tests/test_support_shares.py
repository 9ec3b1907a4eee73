"""zframe.support's information shares against their definition, computed the plain way."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from zframe.support import _information_shares


def _reference(jac: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """``1 - V_j / V_j^(-g)`` by one pseudo-inverse per group; 1 where, without the group,
    parameter j is undetermined (its column of the normal matrix restricted to the
    other rows is in the null space)."""
    a = jac.T @ jac
    var = np.diag(np.linalg.pinv(a))
    out = []
    for g in np.unique(groups):
        rest = jac[groups != g]
        b = rest.T @ rest
        row = []
        for j in range(jac.shape[1]):
            others = [k for k in range(jac.shape[1]) if k != j]
            # j is determined by the other rows iff adding its column raises the rank.
            rank_all = np.linalg.matrix_rank(rest, tol=1e-8 * max(np.abs(rest).max(), 1e-300))
            rank_wo = np.linalg.matrix_rank(rest[:, others], tol=1e-8 * max(np.abs(rest).max(), 1e-300))
            if rank_all == rank_wo:
                row.append(1.0)
            else:
                row.append(1.0 - var[j] / np.diag(np.linalg.pinv(b))[j])
        out.append(row)
    return np.clip(np.array(out), 0.0, 1.0)


@pytest.mark.parametrize("seed", range(6))
def test_shares_match_their_definition(seed):
    rng = np.random.default_rng(seed)
    m = 12
    jac = rng.normal(size=(2 * m, 6)) * np.array([1e-2, 1.0, 3.0, 1.0, 0.5, 2.0])
    groups = np.repeat(rng.integers(0, 4, m), 2)
    got = _information_shares(jac, groups)
    np.testing.assert_allclose(got, _reference(jac, groups), rtol=1e-6, atol=1e-9)


def test_a_group_that_alone_decides_a_parameter_has_all_of_it_and_no_warning():
    rng = np.random.default_rng(3)
    jac = rng.normal(size=(20, 6))
    jac[2:, 4] = 0.0  # only rows 0-1 (group 0) see parameter 4
    groups = np.repeat(np.arange(10), 2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = _information_shares(jac, groups)
    assert got[0, 4] == 1.0
    np.testing.assert_allclose(got, _reference(jac, groups), rtol=1e-6, atol=1e-9)


# ---------------------------------------------------------------------- the widening's weight and correlation


@pytest.mark.parametrize("centres, slices, weight", [
    (1.0, 1.0, 1.0), (2.9, 8.0, 1.0), (3.0, 8.0, 1.0), (3.75, 8.0, 0.5), (4.5, 8.0, 0.0), (20.0, 8.0, 0.0),
    (20.0, 1.4, 1.0), (20.0, 1.875, 0.5), (20.0, 2.25, 0.0), (3.3, 2.1, 0.8),
])
def test_a_parameter_on_few_centres_or_slices_gets_a_share_of_the_widening(centres, slices, weight):
    """Thin (fewer than 3 centres, or one slice): all of it; from 4.5 centres and 2.25
    slices: none; linear between, the larger of the two ramps (3.3 centres in 2.1
    slices: 0.8 by the centres, 0.2 by the slices)."""
    from zframe.support import ParameterSupport

    p = ParameterSupport("position along frame z", centres, slices, ("P2",))
    assert p.weight == pytest.approx(weight, abs=1e-9)
    assert p.thin == (centres < 3.0 or slices < 1.5)
    if 0 < weight < 1:
        assert "only" in p.describe() and f"{centres:.1f} independent centres" in p.describe()


def _gain_and_whitening(rng, n):
    return rng.normal(size=(6, n, 2)), np.repeat(np.eye(2)[None], n, axis=0) * rng.uniform(0.5, 2.0, (n, 1, 1))


def test_systematic_error_of_one_centre_per_tube_is_the_same_shared_or_not():
    from zframe.support import systematic_pose_covariance

    rng = np.random.default_rng(1)
    gain, w = _gain_and_whitening(rng, 5)
    root = rng.normal(size=(5, 2, 2))
    cov = np.einsum("nij,nkj->nik", root, root)
    want = np.einsum("ani,nij,njk,nlk,bnl->ab", gain, w, cov, w, gain)
    for labels in (np.arange(5), -np.ones(5, int), np.array([3, -1, 0, -1, 7])):  # negative: its own
        got = systematic_pose_covariance(gain, w, cov, labels, np.eye(3, 6))[0]
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)


def test_systematic_error_takes_the_correlation_that_moves_the_target_more():
    """Two centres of one tube that pull the target the same way: shared, their errors
    add (4x one centre's variance, against 2x independent); pulling opposite ways:
    independent (a shared error would cancel)."""
    from zframe.support import systematic_pose_covariance

    gain = np.zeros((6, 2, 2))
    gain[3, :, 0] = 1.0  # both centres' u residual moves the target along LPS x alike
    w = np.repeat(np.eye(2)[None], 2, axis=0)
    cov = np.repeat(np.diag([0.04, 0.01])[None], 2, axis=0)
    a = np.eye(3, 6, 3)  # the target moves with the translation
    extra, how = systematic_pose_covariance(gain, w, cov, np.array([4, 4]), a)
    assert how.startswith("shared") and extra[3, 3] == pytest.approx(4 * 0.04)
    gain[3, 1, 0] = -1.0
    extra, how = systematic_pose_covariance(gain, w, cov, np.array([4, 4]), a)
    assert how.startswith("independent") and extra[3, 3] == pytest.approx(2 * 0.04)
    gain[3, 1, 0] = 1.0
    extra, how = systematic_pose_covariance(gain, w, cov, np.array([-1, -1]), a)  # not shared: independent
    assert how.startswith("independent") and extra[3, 3] == pytest.approx(2 * 0.04)
