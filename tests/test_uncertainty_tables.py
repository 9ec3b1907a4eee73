"""The fast forms of zframe.uncertainty's computations against their plain definitions.

The variance components and the slice jackknife are computed from the components'
diagonal and low-rank forms and for all slices at once (issue 21); here they are
checked against the textbook formulas written out with dense matrices and a loop over
the slices, and the tabulated largest-root quantiles against their sample, bit for bit.
"""

from __future__ import annotations

import numpy as np
import pytest
from synthetic_obs import crossing_observations

from zframe import uncertainty as U
from zframe.geometry import load_frame
from zframe.robust import plain_fit
from zframe.solving import MultiSlice, ResidualModel, whitening
from zframe.transform import RigidTransform

FRAME = load_frame("z001")
TRUTH = RigidTransform.from_euler_deg("xyz", [4.0, -6.0, 25.0], [3.0, -2.0, 1.5], intrinsic=False)


def _whitened(seed: int, n_slices: int, tube_sd: float):
    rng = np.random.default_rng(seed)
    bias = rng.normal(0.0, tube_sd, (7, 2))
    planes = np.linspace(-12.0, 12.0, n_slices)
    obs = crossing_observations(FRAME, TRUTH, planes, {"parallel": 0.1, "diagonal": 0.25}, rng, tube_bias_mm=bias)
    fit = plain_fit(MultiSlice, FRAME, obs, TRUTH)
    w = whitening(fit.pose, FRAME, obs)
    res, jac = ResidualModel(FRAME, obs).with_jacobian(fit.pose.rotation, fit.pose.translation, fit.pose.translation)
    res = np.einsum("nij,nj->ni", w, res).ravel()
    jac = np.einsum("nij,njk->nik", w, jac).reshape(-1, 6)
    return obs, w, res, jac


def _dense_variance_components(res, jac, components):
    """The module's definition, written out: ``a_jk = tr(C_j M C_k M)``, ``b_j = r^T C_j
    r``, non-negative least squares by dropping the most negative, ``cov = a^-1 (2
    tr(C_j MEM C_k MEM)) a^-T``."""
    m = np.eye(len(res)) - jac @ np.linalg.pinv(jac)
    cs = [c.dense() for c in components]
    a = np.array([[np.trace(cj @ m @ ck @ m) for ck in cs] for cj in cs])
    b = np.array([res @ c @ res for c in cs])
    active = list(range(len(cs)))
    scales = np.zeros(len(cs))
    while active:
        sub = np.linalg.lstsq(a[np.ix_(active, active)], b[active], rcond=None)[0]
        if (sub >= 0).all():
            scales[active] = sub
            break
        active.pop(int(np.argmin(sub)))
    cov = np.zeros((len(cs), len(cs)))
    if active:
        mem = m @ sum(scales[k] * cs[k] for k in active) @ m
        q = np.array([[2.0 * np.trace(cs[j] @ mem @ cs[k] @ mem) for k in active] for j in active])
        a_inv = np.linalg.pinv(a[np.ix_(active, active)])
        cov[np.ix_(active, active)] = a_inv @ q @ a_inv.T
    return scales, cov


@pytest.mark.parametrize("seed,n_slices,tube_sd", [(1, 7, 0.0), (2, 7, 0.3), (3, 12, 0.15), (4, 4, 0.5)])
def test_variance_components_equal_their_dense_definition(seed, n_slices, tube_sd):
    obs, w, res, jac = _whitened(seed, n_slices, tube_sd)
    components = U.error_components(FRAME, obs, w)
    assert [c.name for c in components] == ["parallel", "diagonal", "tube", "tube slope"]
    scales, cov = U.variance_components(res, jac, components)
    ref_scales, ref_cov = _dense_variance_components(res, jac, components)
    assert ((scales == 0) == (ref_scales == 0)).all()  # the same components dropped
    np.testing.assert_allclose(scales, ref_scales, rtol=1e-9, atol=1e-12 * np.abs(ref_scales).max())
    np.testing.assert_allclose(cov, ref_cov, rtol=1e-8, atol=1e-12 * np.abs(ref_cov).max())
    # Components in another order (the low-rank ones first) give the same, reordered.
    order = [2, 0, 3, 1]
    s2, c2 = U.variance_components(res, jac, [components[i] for i in order])
    np.testing.assert_allclose(s2, scales[order], rtol=1e-9, atol=1e-12 * np.abs(scales).max())
    np.testing.assert_allclose(c2, cov[np.ix_(order, order)], rtol=1e-8, atol=1e-12 * np.abs(cov).max())


@pytest.mark.parametrize("group_by_kind,tube_effect", [(False, True), (True, False), (False, False)])
def test_variance_components_of_fewer_components_equal_their_dense_definition(group_by_kind, tube_effect):
    obs, w, res, jac = _whitened(8, 6, 0.2)
    components = U.error_components(FRAME, obs, w, group_by_kind=group_by_kind, tube_effect=tube_effect)
    scales, cov = U.variance_components(res, jac, components)
    ref_scales, ref_cov = _dense_variance_components(res, jac, components)
    np.testing.assert_allclose(scales, ref_scales, rtol=1e-9, atol=1e-12 * np.abs(ref_scales).max())
    np.testing.assert_allclose(cov, ref_cov, rtol=1e-8, atol=1e-12 * np.abs(ref_cov).max())


def test_variance_components_with_no_sign_of_any_component_are_zero():
    """Residuals that no component explains (all in the fit's own directions): every
    scale comes out negative or zero and is dropped."""
    obs, w, res, jac = _whitened(9, 6, 0.0)
    components = U.error_components(FRAME, obs, w)
    scales, cov = U.variance_components(np.zeros_like(res), jac, components)
    assert np.array_equal(scales, np.zeros(len(components))) and np.array_equal(cov, np.zeros_like(cov))


def _looped_jackknife_excess(res, jac, slice_index, scales, components):
    """The delete-one-slice jackknife's excess as the docstring defines it, slice by
    slice: ``d_s = (J^T J - J_s^T J_s)^-1 J_s^T r``, ``V_J``, ``W = E[V_J]`` under the
    diagonal components, the directions where ``V_J`` exceeds Roy's largest-root limit
    in ``W``'s metric."""
    labels = np.unique(slice_index)
    g = len(labels)
    rows = np.repeat(np.asarray(slice_index), 2)
    jtj = jac.T @ jac
    gains = np.zeros((g, 6, len(res)))
    for k, s in enumerate(labels):
        m = rows == s
        gains[k][:, m] = np.linalg.solve(jtj - jac[m].T @ jac[m], jac[m].T)
    centred = gains - gains.mean(0)
    dev = centred @ res
    v_jack = (g - 1) / g * dev.T @ dev
    e = sum(sc * c.dense() for sc, c in zip(scales, components) if c.diag is not None)
    mm = np.eye(len(res)) - jac @ np.linalg.pinv(jac)
    w_exp = (g - 1) / g * sum(cs @ mm @ e @ mm @ cs.T for cs in centred)
    evals, evecs = np.linalg.eigh(w_exp)
    half, inv_half = evecs * np.sqrt(evals), evecs / np.sqrt(evals)
    mu, vec = np.linalg.eigh(inv_half.T @ v_jack @ inv_half)
    over = mu > U._sampled_largest_root_quantile(6, g - 1)
    if not over.any():
        return None
    qs = half @ vec[:, over]
    return (qs * (mu[over] - 1.0)) @ qs.T


@pytest.mark.parametrize("seed,n_slices,tube_sd", [(5, 9, 0.4), (6, 16, 0.2), (7, 5, 0.0)])
def test_slice_jackknife_equals_the_slice_by_slice_definition(seed, n_slices, tube_sd):
    obs, w, res, jac = _whitened(seed, n_slices, tube_sd)
    components = U.error_components(FRAME, obs, w)
    scales, _ = U.variance_components(res, jac, components)
    shifted = res.copy()  # an error of one slice's own, beyond the model: its centres shifted
    shifted[np.repeat(obs.slice_index, 2) == obs.slice_index.min()] += 1.5
    outcomes = []
    for r in (res, shifted):
        got = U._slice_jackknife_excess(r, jac, jac.T @ jac, obs.slice_index, scales, components)
        ref = _looped_jackknife_excess(r, jac, obs.slice_index, scales, components)
        assert (got is None) == (ref is None)
        if got is not None:
            assert got[1] == len(np.unique(obs.slice_index)) - 1
            np.testing.assert_allclose(got[0], ref, rtol=1e-8, atol=1e-10 * np.abs(ref).max())
        outcomes.append(got is not None)
    assert outcomes[1]  # the shifted slice shows


@pytest.mark.parametrize("dof", [3, 4, 10, 19, 40, 63])
def test_tabulated_largest_root_quantiles_are_their_sample(dof):
    """The table holds what the fixed sample gives, bit for bit (and past it, the sample)."""
    assert U._largest_root_quantile(6, dof) == U._sampled_largest_root_quantile(6, dof)
    assert U._ROOT_QUANTILES_P6_FROM_DOF + len(U._ROOT_QUANTILES_P6) - 1 == 63


def test_largest_root_quantile_beyond_the_table_is_drawn():
    assert U._largest_root_quantile(6, 64) == U._sampled_largest_root_quantile(6, 64)
    assert U._largest_root_quantile(5, 10) == U._sampled_largest_root_quantile(5, 10)
    # Roy's largest root shrinks toward 1 as the degrees of freedom grow.
    assert U._largest_root_quantile(6, 64) < U._largest_root_quantile(6, 63) + 0.05 < U._largest_root_quantile(6, 3)
