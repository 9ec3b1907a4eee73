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
