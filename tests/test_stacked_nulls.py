"""The motion test's split nulls are estimated for many splits at once (stacked matrix
products, issues 21 and 22): each split's result must be the one it gets alone, bit for
bit, whatever the stacking.

The variance components of a stack of fits against one fit at a time, with fits whose
residuals leave different components active (one with none), and the whole motion
test with every split alone (``consistency._STACK_BYTES`` below one matrix) against the
default stacks, on still and ramp-moved frames (a step and a drift).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from synthetic_obs import crossing_observations
from test_ramp import TRUTH, _ramp_observations

from zframe import consistency as C
from zframe import uncertainty as U
from zframe.geometry import load_frame
from zframe.robust import plain_fit
from zframe.solving import MultiSlice, ResidualModel, whitening

FRAME = load_frame("z001")


def _whitened(seed: int, n_slices: int):
    rng = np.random.default_rng(seed)
    planes = np.linspace(-12.0, 12.0, n_slices)
    obs = crossing_observations(FRAME, TRUTH, planes, {"parallel": 0.1, "diagonal": 0.25}, rng,
                                tube_bias_mm=rng.normal(0.0, 0.2, (7, 2)))
    fit = plain_fit(MultiSlice, FRAME, obs, TRUTH)
    w = whitening(fit.pose, FRAME, obs)
    res, jac = ResidualModel(FRAME, obs).with_jacobian(fit.pose.rotation, fit.pose.translation, fit.pose.translation)
    return obs, w, np.einsum("nij,nj->ni", w, res).ravel(), np.einsum("nij,njk->nik", w, jac).reshape(-1, 6)


def _split_bases(obs, jac) -> np.ndarray:
    """Each split's alternative as detect_motion builds it: an orthonormal basis of each
    group's Jacobian columns, in its own rows."""
    rows_slice = np.repeat(obs.slice_index, 2)
    out = []
    for k in sorted(set(obs.slice_index.tolist()))[1:-1]:
        a = rows_slice <= k
        u = np.zeros((len(jac), 12))
        u[a, :6] = np.linalg.svd(jac[a], full_matrices=False)[0]
        u[~a, 6:] = np.linalg.svd(jac[~a], full_matrices=False)[0]
        out.append(u)
    return np.stack(out)


@pytest.mark.parametrize("seed,n_slices", [(1, 7), (2, 9), (3, 5)])
def test_stacked_variance_components_equal_one_fit_at_a_time(seed, n_slices):
    obs, w, res, jac = _whitened(seed, n_slices)
    components = U.error_components(FRAME, obs, w)
    bases = _split_bases(obs, jac)
    rng = np.random.default_rng(seed)
    # Residuals that leave different components active: scaled, a tube's shift added,
    # and none at all (every component dropped).
    lefts = [res * rng.uniform(0.5, 2.0) for _ in bases]
    lefts[0] = np.zeros_like(res)
    if len(lefts) > 1:
        lefts[1] = res + 0.5 * components[-2].basis[:, 0]
    lefts = np.stack([r - u @ (u.T @ r) for r, u in zip(lefts, bases)])
    scales, cov = U.variance_components(lefts, bases, U.ComponentSet(components))
    actives = set()
    for i, (r, u) in enumerate(zip(lefts, bases)):
        one_s, one_c = U.variance_components(r, u, components)
        assert np.array_equal(scales[i], one_s) and np.array_equal(cov[i], one_c), i
        actives.add(tuple(np.flatnonzero(one_s > 0)))
    assert len(actives) >= 2  # the stack mixed fits with different active components


def _motion_fields(m) -> str:
    """Every field, floats as their exact (round-trip) reprs (NaN equal to NaN)."""
    return repr({f.name: getattr(m, f.name) for f in dataclasses.fields(m)})


@pytest.mark.parametrize("shift", [(0.0, 0.0, 0.0), (0.5, 0.5, 0.0), (0.35, 0.0, 0.0)])
def test_motion_test_is_the_same_with_every_split_alone(monkeypatch, shift):
    rng = np.random.default_rng(7)
    obs = _ramp_observations(FRAME, shift, rng)
    fit = plain_fit(MultiSlice, FRAME, obs, TRUTH)
    params = (C.ConsistencyParams(), C.ConsistencyParams(slice_shift=False))
    stacked = [C.detect_motion(FRAME, obs, fit.pose, p) for p in params]
    monkeypatch.setattr(C, "_STACK_BYTES", 1)  # one split per stack
    monkeypatch.setattr(U, "_DENSE_KEPT_BYTES", 0)  # and the dense components made again each time
    alone = [C.detect_motion(FRAME, obs, fit.pose, p) for p in params]
    for a, b in zip(stacked, alone):
        assert _motion_fields(a) == _motion_fields(b)
    if shift != (0.0, 0.0, 0.0):
        assert stacked[0].moved  # the test saw the moves it is meant to (a drift or a step)
