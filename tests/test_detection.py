"""Blob detection (zframe.detection): centres, flipping, robustness to intensity, shape
scores, split and joined sections, cross-slice continuity, bounds, bad input.

Expected centres come from the geometry the images are drawn from (supersampled discs
of known centre, the phantom's truth crossings), never from the detector itself.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import cv2
from scipy import ndimage as ndi

from zframe import io, phantom
from zframe.detection import (
    Blob,
    DetectionParams,
    SliceDetections,
    continuity_scores,
    detect_slice,
    detect_volume,
    rank_detections,
)
from zframe.localization import localize
from zframe.transform import rotation_error_deg

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"
if not REAL.is_dir():
    REAL = Path("/work/shared/data/real")


def _bench():
    """benchmarks/bench_detection.py as a module (its clinical-like volume builder)."""
    spec = importlib.util.spec_from_file_location("bench_detection", ROOT / "benchmarks" / "bench_detection.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def disc_image(shape, centre_rc, radius_px, bite=None, ellipse=(1.0, 1.0), sub=8, psf_px=0.6, signal=1000.0):
    """Fluid share of each pixel of a disc (or an ellipse with semi-axes
    ``radius * ellipse`` along rows, cols), supersampled ``sub`` x ``sub``, minus an
    optional ``bite = (centre_rc, radius_px)`` disc; Gaussian PSF ``psf_px`` (sigma)."""
    rr = (np.arange(shape[0] * sub) + 0.5) / sub - 0.5
    cc = (np.arange(shape[1] * sub) + 0.5) / sub - 0.5
    y, x = np.meshgrid(rr, cc, indexing="ij")
    inside = ((y - centre_rc[0]) / ellipse[0]) ** 2 + ((x - centre_rc[1]) / ellipse[1]) ** 2 <= radius_px**2
    if bite is not None:
        inside &= np.hypot(y - bite[0][0], x - bite[0][1]) > bite[1]
    frac = inside.reshape(shape[0], sub, shape[1], sub).mean(axis=(1, 3))
    return signal * ndi.gaussian_filter(frac, psf_px) if psf_px else signal * frac


def rician(img, sigma, rng):
    return np.hypot(img + rng.normal(0, sigma, img.shape), rng.normal(0, sigma, img.shape))


# ----------------------------------------------------------------- flipping (issue 13)
def test_flip_centre_on_a_bitten_disc_of_known_centre():
    """A bubble bites 1.6-1.8 mm into a 3 mm section: the centroid is pulled about one
    pixel away from the bite; the flipping method puts the centre back within 0.35 px
    (measured: 0.11-0.30 px at SNR 20 over these bites and noise seeds)."""
    centre = np.array([40.37, 51.81])  # pixels; 0.5 mm pixels, r = 6 px
    flip_err, cen_err = [], []
    for offset, radius in (((-4.6, 0.8), 3.2), ((4.2, -2.9), 3.4)):
        img = disc_image((96, 104), centre, 6.0, bite=(centre + np.array(offset), radius))
        for seed in range(3):
            det = detect_slice(rician(img, 50.0, np.random.default_rng(seed)), (0.5, 0.5), 3.0, "flip")
            assert len(det.blobs) == 1
            b = det.blobs[0]
            assert b.damaged and b.damage_fraction > 0.04
            flip_err.append(np.linalg.norm(b.centre_rc - centre))
            cen_err.append(np.linalg.norm(b.centroid_rc - centre))
    assert min(cen_err) > 0.8, cen_err
    assert max(flip_err) < 0.35 and np.mean(flip_err) < 0.3 * np.mean(cen_err), (flip_err, cen_err)


def test_flipping_does_not_fire_on_intact_blobs():
    """Issue 13: how often the flipping method repairs an intact section. Measured on
    paper (SNR 20) and low-snr (SNR 5, tissue and a capsule) phantoms: 0 of 98 + 0 of 98
    here; any firing must leave the centre where the centroid is."""
    fired, total = 0, 0
    for scenario in ("paper", "low-snr"):
        for seed in (0, 1):
            v = phantom.render(phantom.load_scenario(scenario), seed).volume
            for k in range(v.n_slices):
                for b in detect_slice(v.voxels[k], v.pixel_spacing_mm, 3.0, "flip").blobs:
                    total += 1
                    fired += b.damaged
                    if not b.damaged:
                        assert np.array_equal(b.centre_rc, b.centroid_rc)
    assert total >= 196
    assert fired / total <= 0.01, f"flipping fired on {fired} of {total} intact blobs"


def test_flip_and_centroid_agree_on_intact_blobs():
    v = phantom.render(phantom.load_scenario("paper"), 3).volume
    for k in (0, 3, 6):
        a = detect_slice(v.voxels[k], v.pixel_spacing_mm, 3.0, "flip").blobs
        b = detect_slice(v.voxels[k], v.pixel_spacing_mm, 3.0, "centroid").blobs
        assert [x.centre_rc.tolist() for x in a] == [x.centre_rc.tolist() for x in b]


# ----------------------------------------------------------------- centres
def test_centres_are_unbiased_on_the_truth_crossings():
    """Noise-free phantom: every tube section's centre lies on the truth crossing
    (< 0.02 px parallel, < 0.03 px diagonal); with noise at SNR 20 the error is small and
    its mean over all sections has no bias beyond noise."""
    for snr, tol_par, tol_diag in ((None, 0.02, 0.03), (20.0, 0.12, 0.2)):
        ph = phantom.render(phantom.load_scenario("paper", snr=snr), 4)
        _, rc = ph.crossings()
        diag = np.array([not t.is_parallel for t in ph.frame.tubes])
        errs = []
        for k in range(ph.volume.n_slices):
            det = detect_slice(ph.volume.voxels[k], ph.volume.pixel_spacing_mm, 3.0, "centroid")
            c = np.array([b.centre_rc for b in det.blobs])
            assert len(c) == 7
            for t in range(7):
                d = c - rc[k, t]
                j = int(np.argmin(np.hypot(d[:, 0], d[:, 1])))
                errs.append(d[j])
                assert np.hypot(*d[j]) < (tol_diag if diag[t] else tol_par), (snr, k, t, d[j])
        errs = np.array(errs)
        if snr is not None:
            assert np.all(np.abs(errs.mean(axis=0)) < 3 * errs.std(axis=0) / np.sqrt(len(errs)) + 0.005)


def test_centre_covariance_matches_the_scatter():
    """``centre_cov_rc`` predicts the centroid's scatter under noise (within 30 %)."""
    centre = np.array([30.4, 33.7])
    clean = disc_image((64, 68), centre, 6.0)
    rng = np.random.default_rng(5)
    cs, covs = [], []
    for _ in range(40):
        b = detect_slice(clean + rng.normal(0, 60.0, clean.shape) + 200.0, (0.5, 0.5), 3.0).blobs[0]
        cs.append(b.centre_rc)
        covs.append(b.centre_cov_rc)
    measured = np.var(np.array(cs), axis=0, ddof=1)
    predicted = np.diag(np.mean(covs, axis=0))
    assert np.all(np.abs(measured / predicted - 1.0) < 0.45), (measured, predicted)


# ----------------------------------------------------------------- no single global level
def _with_outliers(img, rc_free, spacing, signal):
    """A hot pixel at 10x and a 3 mm marker (1.5 mm radius) at 3x the tube signal."""
    out = img.astype(np.float64).copy()
    out[int(rc_free[0]), int(rc_free[1])] = 10 * signal
    rr, cc = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    d = np.hypot((rr - rc_free[0] - 12 / spacing[0]) * spacing[0], (cc - rc_free[1]) * spacing[1])
    out += 3 * signal * np.clip((1.5 - d) / spacing[0] + 0.5, 0, 1)
    return out


def test_hot_pixel_and_bright_marker_do_not_hide_the_frame():
    """Issue 9 section 5: one hot pixel at 10x and a marker at 3x the tube signal once
    set the thresholds and hid a fully visible frame."""
    ph = phantom.render(phantom.load_scenario("paper"), 2)
    vol = ph.volume
    _, rc = ph.crossings()
    centre = np.nanmean(rc.reshape(-1, 2), axis=0)
    vox = np.stack([_with_outliers(vol.voxels[k], centre + [0.0, 10.0], vol.pixel_spacing_mm, 1000.0)
                    for k in range(vol.n_slices)]).astype(np.float32)
    for k in range(vol.n_slices):
        det = detect_slice(vox[k], vol.pixel_spacing_mm, 3.0, "flip")
        assert det.n_impulses >= 1
        c = np.array([b.centre_rc for b in det.blobs])
        for t in range(7):
            assert np.hypot(*(c - rc[k, t]).T).min() < 0.2, (k, t)
    loc = localize(replace(vol, voxels=vox))
    assert loc.ok, loc.error
    assert np.linalg.norm(loc.pose.translation - ph.frame_to_lps.translation) < 0.05
    assert rotation_error_deg(loc.pose, ph.frame_to_lps) < 0.1


@pytest.fixture(scope="module")
def clinical():
    """One volume of the phantom generator's ``clinical`` scenario, seed 1, with truth."""
    return _bench().clinical_volume(1)


def test_clinical_scenario_recall(clinical):
    """Thighs with a fat rim as bright as the tubes, vessels, falloff to SNR 4-5, air
    pockets making crescents: every visible crossing apart from its neighbours (>= 7 mm)
    has a candidate within 2 mm, and nearly all the others (measured on this seed: all
    of them); candidates stay few."""
    vol, rc, vis = clinical
    dets = {k: detect_slice(vol.voxels[k], vol.pixel_spacing_mm, 3.0, "flip") for k in range(vol.n_slices)}
    found = _bench().recall(dets, rc, vis, vol.pixel_spacing_mm)
    sr, sc = vol.pixel_spacing_mm
    apart = np.zeros(vis.shape, bool)
    for k in range(vis.shape[0]):
        for t in np.flatnonzero(vis[k]):
            others = [u for u in np.flatnonzero(np.isfinite(rc[k, :, 0])) if u != t]
            d = [np.hypot((rc[k, u, 0] - rc[k, t, 0]) * sr, (rc[k, u, 1] - rc[k, t, 1]) * sc) for u in others]
            apart[k, t] = min(d, default=np.inf) >= 7.0
    assert found[apart].mean() == 1.0, np.argwhere(apart & ~found)
    assert found[vis].mean() >= 0.97
    assert max(len(d.blobs) for d in dets.values()) <= DetectionParams().max_candidates
    assert np.mean([len(d.blobs) for d in dets.values()]) < 10


def test_bright_anatomy_does_not_set_the_thresholds():
    """The same slice with and without a bright region twice the tube signal beside the
    frame gives the same tube centres."""
    ph = phantom.render(phantom.load_scenario("paper"), 5)
    img = ph.volume.voxels[3].astype(np.float64)
    rr, cc = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    _, rc = ph.crossings()
    right = np.nanmax(rc[3, :, 1]) + 30
    thigh = 2000.0 * (np.hypot((rr - 128) / 90.0, (cc - right - 60) / 55.0) <= 1.0)
    thigh = ndi.gaussian_filter(thigh * (1 + 0.15 * ndi.gaussian_filter(np.random.default_rng(0).normal(size=img.shape), 4) * 4), 1)
    a = detect_slice(img, ph.volume.pixel_spacing_mm, 3.0).blobs
    b = detect_slice(img + thigh, ph.volume.pixel_spacing_mm, 3.0).blobs
    ca = np.array([x.centre_rc for x in a])
    cb = np.array([x.centre_rc for x in b])
    for c in ca:
        assert np.hypot(*(cb - c).T).min() < 0.02
    assert sorted(x.score for x in b)[-7:] == pytest.approx(sorted(x.score for x in a)[-7:], abs=0.05)


# ----------------------------------------------------------------- shape, splits, joins
def test_sections_run_together_are_parted():
    """Two sections 7 mm apart (a diagonal next to its corner tube) are two blobs, each
    within 0.25 mm of its own centre; one ellipse as long as both is not parted."""
    c1, c2 = np.array([30.3, 30.8]), np.array([30.6, 44.6])  # 0.5 mm pixels: 6.9 mm apart
    img = disc_image((64, 80), c1, 6.0) + disc_image((64, 80), c2, 6.0, ellipse=(1.0, 1.3))
    img = rician(img, 40.0, np.random.default_rng(1))
    det = detect_slice(img, (0.5, 0.5), 3.0, "flip")
    assert len(det.blobs) == 2 and all(b.split for b in det.blobs)
    for c in (c1, c2):
        assert min(np.hypot(*(b.centre_rc - c)) for b in det.blobs) * 0.5 < 0.25
    long = rician(disc_image((64, 80), [32.2, 40.1], 6.0, ellipse=(1.0, 2.2)), 40.0, np.random.default_rng(2))
    det = detect_slice(long, (0.5, 0.5), 3.0, "flip")
    assert len(det.blobs) == 1 and not det.blobs[0].split
    assert np.hypot(*(det.blobs[0].centre_rc - [32.2, 40.1])) < 0.1


def test_partial_views_split_merged_sections():
    """Slab past the tube ends (scenario partial): where the diagonal runs into its corner
    tube the old detector gave one blob 3-4 mm from both; now each crossing has a blob."""
    ph = phantom.render(phantom.load_scenario("partial"), 0)
    _, rc = ph.crossings()
    det = detect_slice(ph.volume.voxels[2], ph.volume.pixel_spacing_mm, 3.0, "flip")
    c = np.array([b.centre_rc for b in det.blobs])
    for t in np.flatnonzero(np.isfinite(rc[2, :, 0])):
        assert np.hypot(*(c - rc[2, t]).T).min() * 0.5 < 0.5, t
    assert any(b.split for b in det.blobs)


@pytest.mark.parametrize("band_px", [2.4, 4.0])
def test_fragments_of_one_section_are_one_candidate(band_px):
    """A diagonal section cut in two by a dark band across it (the z003 scan shows such
    sections): one candidate near the section's centre, kept whole when the band is
    narrow, joined from its two fragments when the band parts them."""
    centre = np.array([36.2, 40.7])
    img = disc_image((72, 80), centre, 6.0, ellipse=(1.0, 1.6))
    img[:, np.abs(np.arange(80) - centre[1]) < band_px / 2] *= 0.02
    img = rician(img, 30.0, np.random.default_rng(3))
    det = detect_slice(img, (0.5, 0.5), 3.0, "flip")
    assert len(det.blobs) == 1, [(b.centre_rc, b.area_mm2) for b in det.blobs]
    b = det.blobs[0]
    assert not b.split and (b.merged or band_px < 3)
    assert np.hypot(*(b.centre_rc - centre)) < 0.5


def test_score_prefers_tube_sized_sections():
    """Ranking: a tube section over a smaller vessel, a long band and a small speck."""
    img = (disc_image((96, 200), [48.0, 30.0], 6.0)                      # tube, r = 3 mm
           + disc_image((96, 200), [48.0, 70.0], 3.0)                    # vessel, r = 1.5 mm
           + disc_image((96, 200), [48.0, 140.0], 4.0, ellipse=(1.0, 10.0)))  # fold 40 x 4 mm
    det = detect_slice(rician(img, 30.0, np.random.default_rng(4)), (0.5, 0.5), 3.0)
    assert np.hypot(*(det.blobs[0].centre_rc - [48, 30])) < 0.3 and det.blobs[0].score > 0.9
    scores = {round(b.centre_rc[1] / 10): b.score for b in det.blobs}
    assert scores.get(7, 0.0) < 0.6
    assert 14 not in scores  # the fold is rejected as too elongated ...
    assert any("elongated" in why or "large" in why for _, why in det.rejected)  # ... and said so


# ----------------------------------------------------------------- continuity
def test_continuity_scores_tubes_above_strays():
    """Every tube section of a paper phantom continues in its neighbours (continuity
    > 0.7 in the middle slices); a disc present in one slice only has continuity 0."""
    ph = phantom.render(phantom.load_scenario("paper"), 6)
    vol = ph.volume
    vox = vol.voxels.astype(np.float64).copy()
    vox[3] += disc_image(vox.shape[1:], [25.0, 25.0], 6.0)
    vol = replace(vol, voxels=vox.astype(np.float32))
    dets = {k: detect_slice(vol.voxels[k], vol.pixel_spacing_mm, 3.0) for k in range(vol.n_slices)}
    cont = continuity_scores(dets, vol)
    assert set(cont) == set(dets)
    stray = [i for i, b in enumerate(dets[3].blobs) if np.hypot(*(b.centre_rc - [25, 25])) < 1]
    assert len(stray) == 1 and cont[3][stray[0]] == 0.0
    for k in range(1, 6):
        tubes = [i for i, b in enumerate(dets[k].blobs) if np.hypot(*(b.centre_rc - [25, 25])) > 5]
        assert len(tubes) == 7 and cont[k][tubes].min() > 0.7, (k, cont[k])
    ranked = rank_detections(dets, cont)
    assert np.hypot(*(ranked[3].blobs[-1].centre_rc - [25, 25])) < 1  # ranked last
    assert all(np.isfinite(b.continuity) for d in ranked.values() for b in d.blobs)
    assert dets[3].blobs[0].continuity != dets[3].blobs[0].continuity  # inputs untouched (NaN)
    one = continuity_scores({3: dets[3]}, vol)
    assert np.isnan(one[3]).all()  # no neighbour slice: unknown, not zero


def test_detect_volume_ranks_by_likelihood(clinical):
    """Clinical phantom: ``detect_volume`` ranks by likelihood; tube sections away from
    the stack's and the tubes' ends continue (continuity > 0.8); the most likely
    candidates of each slice are tube sections at least as often as by score alone."""
    vol, rc, vis = clinical
    dets = detect_volume(vol, 3.0, "flip")
    assert sorted(dets) == list(range(vol.n_slices))
    for d in dets.values():
        lk = [x.likelihood for x in d.blobs]
        assert lk == sorted(lk, reverse=True) and len(lk) <= d.params.max_candidates
    assert _bench().recall(dets, rc, vis, vol.pixel_spacing_mm)[vis].mean() >= 0.97
    sr = vol.pixel_spacing_mm[0]
    inner_tube, prec_lk, prec_score = [], [], []
    for k, d in dets.items():
        if not vis[k].any():
            continue
        is_tube = np.array([np.hypot(*(rc[k][vis[k]] - x.centre_rc).T).min() * sr < 2.0 for x in d.blobs])
        if 2 <= k <= vol.n_slices - 3 and vis[k - 2:k + 3].all():
            inner_tube += [x.continuity for x, t in zip(d.blobs, is_tube) if t]
        n = int(vis[k].sum())
        by_score = np.argsort([-x.score for x in d.blobs], kind="stable")[:n]
        prec_lk.append(is_tube[:n].mean())
        prec_score.append(is_tube[by_score].mean())
    assert len(inner_tube) > 50
    assert np.median(inner_tube) > 0.8 and np.mean(np.array(inner_tube) > 0.5) > 0.9, inner_tube
    assert np.mean(prec_lk) >= np.mean(prec_score) and np.mean(prec_lk) > 0.9, (np.mean(prec_lk), np.mean(prec_score))


# ----------------------------------------------------------------- real scans
@pytest.mark.skipif(not (REAL / "BRP2021_2_AX_TSE_T2_COVER_TEMPLATE_z003.nrrd").exists(), reason="real scans absent")
def test_real_z003_scan_finds_the_nine_tubes():
    """Unmasked z003 TSE scan: the nine tubes in the middle slices, each as one candidate
    (the diagonal sections that show a dark notch or split are not doubled)."""
    vol = io.load(REAL / "BRP2021_2_AX_TSE_T2_COVER_TEMPLATE_z003.nrrd")
    for k in range(7, 14):
        det = detect_slice(vol.voxels[k], vol.pixel_spacing_mm, 3.0, "flip")
        strong = [b for b in det.blobs if b.score >= 0.5]
        assert len(strong) == 9, (k, [(b.centre_rc.round(), round(b.score, 2)) for b in det.blobs])
        c = np.array([b.centre_rc for b in strong])
        gaps = np.hypot(*(c[:, None] - c[None]).transpose(2, 0, 1))[np.triu_indices(9, 1)]
        assert gaps.min() * vol.pixel_spacing_mm[0] > 10.0  # no section counted twice


# ----------------------------------------------------------------- bounds and bad input
@pytest.mark.parametrize("spacing", [(2e-5, 2e-5), (1e-9, 1e-9), (60.0, 60.0), (0.5, 2e-5)])
def test_implausible_pixel_spacing_stays_bounded(spacing):
    """Kernels are clamped in pixels: a 2e-5 mm spacing once asked for a 10^5-pixel
    smoothing kernel (36 s for 7 slices); 1e-9 ended in an OpenCV error."""
    img = disc_image((64, 64), [32.0, 32.0], 6.0) + np.random.default_rng(0).normal(0, 10, (64, 64))
    det = detect_slice(img, spacing, 3.0, "flip")
    assert isinstance(det, SliceDetections)
    p = DetectionParams(max_kernel_px=16)
    det = detect_slice(img, spacing, 3.0, params=p)
    assert det.params is p


@pytest.mark.parametrize("bad, match", [
    (dict(image=np.zeros((8, 8, 3))), "2D"),
    (dict(image=np.full((16, 16), np.nan)), "NaN"),
    (dict(pixel_spacing_mm=(0.5,)), "two numbers"),
    (dict(pixel_spacing_mm=(0.5, -1.0)), "positive"),
    (dict(pixel_spacing_mm=(np.nan, 0.5)), "finite"),
    (dict(tube_radius_mm=0.0), "tube_radius_mm"),
    (dict(tube_radius_mm=np.nan), "tube_radius_mm"),
    (dict(centre_method="median"), "centre_method"),
])
def test_bad_input_is_refused_with_a_message(bad, match):
    args = dict(image=np.zeros((16, 16)), pixel_spacing_mm=(0.5, 0.5), tube_radius_mm=3.0, centre_method="flip")
    args.update(bad)
    with pytest.raises(ValueError, match=match):
        detect_slice(**args)
    with pytest.raises(TypeError):
        detect_slice(np.zeros((8, 8), complex), (0.5, 0.5))


def test_params_validated_and_documented():
    doc = DetectionParams.__doc__
    for f in dataclasses.fields(DetectionParams):
        assert f.name in doc, f"DetectionParams.{f.name} is not documented"
    for bad in (dict(seed_snr=-1.0), dict(smooth_mm=np.nan), dict(max_crossing_deg=80.0, max_accept_deg=60.0),
                dict(support_fraction=0.6), dict(max_candidates=0)):
        with pytest.raises(ValueError):
            DetectionParams(**bad)


def test_rejections_are_listed_with_their_reason():
    img = disc_image((80, 80), [40.0, 40.0], 6.0)
    img[2:6, 60:64] += 900.0  # a 2 x 2 mm speck: too small
    img += disc_image((80, 80), [40.0, 78.5], 6.0)  # a section cut by the image border
    det = detect_slice(rician(img, 20.0, np.random.default_rng(0)), (0.5, 0.5), 3.0)
    reasons = " | ".join(why for _, why in det.rejected)
    assert len(det.blobs) == 1 and "too small" in reasons and "border" in reasons
    assert all(np.shape(rc) == (2,) for rc, _ in det.rejected)


def test_blob_fields_have_defaults_for_hand_made_blobs():
    b = Blob(np.zeros(2), np.zeros(2), 28.0, 1.0, 1.0, np.array([3.0, 3.0]), 0.0)
    assert b.score == 1.0 and np.isnan(b.continuity) and not b.split and not b.merged


# ----------------------------------------------------------------- one pass for all candidates (issue 21)
# The detector measures every candidate of a slice at once (mosaics of their boxes); these
# tests hold that fast path to the straightforward per-candidate computation it replaces,
# and OpenCV's morphology to the scipy.ndimage operations the flip method was written with.
from zframe import detection as D  # noqa: E402


@pytest.fixture(scope="module")
def several_slices():
    """Slices that exercise the common path, the fallbacks and the flip repair."""
    out = []
    for name, ks in (("paper", (0, 3, 6)), ("bubbles", (1, 3, 5)), ("clinical", (2, 9, 16))):
        ph = phantom.render(phantom.load_scenario(name), seed=1)
        out += [(ph.volume.voxels[k], ph.volume.pixel_spacing_mm) for k in ks]
    return out


def test_opencv_morphology_equals_scipy_ndimage():
    rng = np.random.default_rng(7)
    for _ in range(400):
        m = rng.random(tuple(rng.integers(2, 30, 2))) < rng.uniform(0.2, 0.8)
        assert np.array_equal(D._fill_holes(m), ndi.binary_fill_holes(m))
        assert np.array_equal(D._binary(cv2.erode, m, D._CROSS), ndi.binary_erosion(m))
        for it in (1, 2, 3):
            assert np.array_equal(D._binary(cv2.dilate, m, D._CROSS, it), ndi.binary_dilation(m, iterations=it))
        opened = D._binary(cv2.dilate, D._binary(cv2.erode, m, D._SQUARE2), D._SQUARE2, anchor=(0, 0))
        assert np.array_equal(opened, ndi.binary_opening(m, structure=np.ones((2, 2))))
        n, lab = cv2.connectedComponents(m.view(np.uint8), connectivity=4, ltype=cv2.CV_32S)
        ref, n_ref = ndi.label(m)
        assert n - 1 == n_ref and np.array_equal(lab, ref)  # same numbering: the largest piece is the same


def _stages_to_regions(img, spacing, method, p):
    """``detect_slice``'s stages up to the merged regions, for the tests that check the
    later ones: (geometry, maps, components, regions, batch)."""
    img, spacing, r = D._check_inputs(img, spacing, 3.0, method)
    g = D._geometry(img.shape, spacing, r, p)
    maps = D._slice_maps(img, g, p)
    comps = D._components(maps, p, [])
    regions, batch = D._regions(comps, maps, g, p, [])
    return g, maps, comps, D._merge_fragments(regions, g, p), batch


def test_all_candidates_at_once_equal_one_by_one(several_slices):
    """The mosaic path of the regions gives, bit for bit, what the per-component path
    (:func:`zframe.detection._regions_of`) gives on each component."""
    p = DetectionParams()
    n_batch = 0
    for img, spacing in several_slices:
        img, spacing, r = D._check_inputs(img, spacing, 3.0, "flip")
        g = D._geometry(img.shape, spacing, r, p)
        maps = D._slice_maps(img, g, p)
        comps = D._components(maps, p, [])
        regions, _ = D._regions(comps, maps, g, p, [])
        b_c, _, b_m, s_m = comps.local.astype(np.float32)
        ref = []
        for i in range(len(comps.ids)):
            sl = comps.slices(i)
            ref += D._regions_of(comps.canvas[sl] == -comps.ids[i], sl, maps.contrast[sl] - b_c[i],
                                 (maps.matched[sl] - b_m[i]) / s_m[i], g, p, [])
        assert len(regions) == len(ref)
        for a, b in zip(regions, ref):
            n_batch += a.comp >= 0
            assert a.sl == b.sl and np.array_equal(a.mask, b.mask) and np.array_equal(a.core, b.core)
            assert (a.peak, a.snr, a.solidity, a.area, a.support_area) == (b.peak, b.snr, b.solidity, b.area, b.support_area)
            assert np.array_equal(a.axes, b.axes) and a.split == b.split
    assert n_batch > 50  # the fast path did the work


def _reference_blob(img, smooth, labels, j, sl, ring, sigma, bg_global):
    """Centroid, covariance, axes, area, peak and box of candidate ``j`` measured the
    straightforward way: its own patch (two ring widths around its box), cv2.moments."""
    pr, pc = ring
    r0, c0 = max(sl[0].start - 2 * pr, 0), max(sl[1].start - 2 * pc, 0)
    r1, c1 = min(sl[0].stop + 2 * pr, img.shape[0]), min(sl[1].stop + 2 * pc, img.shape[1])
    patch, lab = img[r0:r1, c0:c1].astype(np.float64), labels[r0:r1, c0:c1]
    mask, unclaimed = lab == j, lab == 0
    inner = ndi.binary_dilation(mask, D._ellipse_struct(max(1, pr // 2), max(1, pc // 2))) & (unclaimed | mask | (lab == -j))
    ring_px = ndi.binary_dilation(inner, D._ellipse_struct(pr, pc)) & ~inner & unclaimed
    bg = float(np.median(patch[ring_px])) if ring_px.sum() >= 8 else bg_global
    w = np.where(inner, patch - bg, 0.0)
    m = cv2.moments(w)
    cy, cx = m["m01"] / m["m00"], m["m10"] / m["m00"]
    yy, xx = np.nonzero(inner)
    cov = sigma**2 * np.cov(np.stack([yy, xx]), bias=True) * len(yy) / m["m00"] ** 2 * 1.0
    cov += sigma**2 * len(yy) * np.outer([yy.mean() - cy, xx.mean() - cx], [yy.mean() - cy, xx.mean() - cx]) / m["m00"] ** 2
    ys, xs = np.nonzero(mask)
    return (np.array([cy + r0, cx + c0]), cov, float(mask.sum()), float(smooth[r0:r1, c0:c1][mask].max()) - bg,
            (r0 + ys.min(), c0 + xs.min(), r0 + ys.max() + 1, c0 + xs.max() + 1))


def test_all_candidates_measured_at_once_equal_their_own_patches(several_slices):
    """Every blob's centroid, its noise covariance, area, peak and box as a per-candidate
    measurement on its own patch gives them (scipy dilations, np.median, cv2.moments)."""
    p = DetectionParams()
    n = 0
    for img, spacing in several_slices:
        g, maps, comps, regions, batch = _stages_to_regions(img, spacing, "centroid", p)
        labels = D._label_image(regions, comps, batch, maps, p)
        kept = D._select(regions, img.shape, g, p, [])
        blobs = D._measure(kept, labels, maps, g, p, "centroid")
        assert len(blobs) == len(kept)
        for (j, reg, _), b in zip(kept, blobs):
            c, cov, area, peak, box = _reference_blob(maps.image, maps.smooth, labels, j, reg.sl, g.ring_px,
                                                      maps.noise_sigma, maps.background)
            assert np.abs(b.centroid_rc - c).max() < 1e-9
            assert np.allclose(b.centre_cov_rc, cov, rtol=1e-9, atol=1e-15)
            assert b.area_mm2 == area * spacing[0] * spacing[1] and abs(b.peak - peak) < 1e-6 * max(1.0, abs(peak))
            assert b.bbox == box
            n += 1
    assert n > 50


def test_detections_do_not_depend_on_earlier_calls():
    """A slice gives the same detections whatever was detected before (the per-shape,
    per-spacing kernel cache holds no state between slices), and the parameters pass
    through detect_volume."""
    ph = phantom.render(phantom.load_scenario("paper"), seed=2)
    vol = ph.volume
    first = detect_slice(vol.voxels[3], vol.pixel_spacing_mm, 3.0, "flip")
    detect_slice(vol.voxels[1][:200, :180], (0.7, 0.6), 2.0, "centroid", params=DetectionParams(ring_mm=4.0))
    again = detect_slice(vol.voxels[3], vol.pixel_spacing_mm, 3.0, "flip")
    assert [b.centre_rc.tolist() for b in first.blobs] == [b.centre_rc.tolist() for b in again.blobs]
    p = DetectionParams(max_candidates=5, ring_mm=3.0)
    dets = detect_volume(vol, 3.0, "flip", slices=[2, 3], params=p)
    assert all(d.params is p and len(d.blobs) <= 5 for d in dets.values())


def test_full_resolution_maps_find_the_same_centre():
    """With the half-resolution background and matched filter switched off
    (``half_res_open_px``) a clean disc is found at the same centre (the half-resolution
    maps are a speed-up, not a different detector)."""
    centre = np.array([40.31, 51.77])
    img = rician(disc_image((96, 104), centre, 6.0), 30.0, np.random.default_rng(3))
    a = detect_slice(img, (0.5, 0.5), 3.0)
    b = detect_slice(img, (0.5, 0.5), 3.0, params=DetectionParams(half_res_open_px=10_000))
    assert len(a.blobs) == len(b.blobs) == 1
    assert np.linalg.norm(a.blobs[0].centre_rc - centre) < 0.15 and np.linalg.norm(b.blobs[0].centre_rc - centre) < 0.15


# ----------------------------------------------------------------- issue 21: the faster paths held to the ones they replace
def test_blank_slice_shortcut_equals_the_full_computation(monkeypatch):
    """A slice of exact zeros (the masked-out slices of a masked scan) returns before the
    maps are computed; the full computation gives the same detections, and a slice with
    a single non-zero pixel is not taken for blank."""
    zeros = np.zeros((64, 72), np.float32)
    fast = detect_slice(zeros, (0.7, 0.7), 3.0, "flip")
    monkeypatch.setattr(D, "_all_zero", lambda img, bg, sigma: False)
    full = detect_slice(zeros, (0.7, 0.7), 3.0, "flip")
    monkeypatch.undo()
    for f in dataclasses.fields(SliceDetections):
        assert getattr(fast, f.name) == getattr(full, f.name), f.name
    assert fast.blobs == [] and fast.scale == 0.0 and fast.noise_sigma == 0.0
    one = zeros.copy()
    one[30, 40] = 5.0
    assert not D._all_zero(one, *D._robust_background(one))
    assert D._all_zero(zeros, *D._robust_background(zeros))


def test_grid_values_equal_the_per_axis_formula():
    """:func:`zframe.detection._grid_at` gives, bit for bit, the per-axis bilinear
    formula it was written as (``(v + 0.5) n_grid / n_pixels - 0.5``, clipped), and
    cv2.resize's upsampling to within its float32 weights."""
    rng = np.random.default_rng(11)
    for _ in range(200):
        gr, gc = (int(v) for v in rng.integers(1, 9, 2))
        rows, cols = (int(v) for v in rng.integers(16, 300, 2))
        grids = rng.normal(size=(3, gr, gc))
        y, x = rng.integers(0, rows, 40), rng.integers(0, cols, 40)
        v = (np.array([y, x], float) + 0.5) * np.array([[gr], [gc]], float) / np.array([[rows], [cols]], float) - 0.5
        last = np.array([[gr - 1], [gc - 1]])
        v = np.minimum(np.maximum(v, 0.0), last)
        (y0, x0) = i0 = v.astype(int)
        y1, x1 = np.minimum(i0 + 1, last)
        fy, fx = v - i0
        ref = (1 - fy) * ((1 - fx) * grids[:, y0, x0] + fx * grids[:, y0, x1]) + fy * (
            (1 - fx) * grids[:, y1, x0] + fx * grids[:, y1, x1])
        got = D._grid_at(grids, (rows, cols), y, x)
        assert np.array_equal(got, ref)
        up = cv2.resize(grids[0], (cols, rows), interpolation=cv2.INTER_LINEAR)
        assert np.allclose(got[0], up[y, x], rtol=0, atol=1e-5)  # cv2 weighs in float32


def test_components_are_the_support_pieces_of_the_seeds(several_slices):
    """Each component marked by the seeded flood fills (one mask buffer per slice) is
    exactly the 8-connected piece of the support holding its strongest seed, as an
    independent labelling of the support (cv2.connectedComponents) finds it, and its box
    is that piece's bounding box."""
    p = DetectionParams()
    n = 0
    for img, spacing in several_slices:
        img, spacing, r = D._check_inputs(img, spacing, 3.0, "flip")
        g = D._geometry(img.shape, spacing, r, p)
        maps = D._slice_maps(img, g, p)
        support = maps.support == 1.0
        _, lab = cv2.connectedComponents(support.view(np.uint8), connectivity=8, ltype=cv2.CV_32S)
        comps = D._components(maps, p, [])
        for i, k in enumerate(comps.ids):
            piece = comps.canvas == -k
            ys, xs = np.nonzero(piece)
            assert len(np.unique(lab[piece])) == 1 and np.array_equal(piece, lab == lab[ys[0], xs[0]])
            assert tuple(comps.boxes[i]) == (ys.min(), ys.max() + 1, xs.min(), xs.max() + 1)
            n += 1
    assert n > 30


def _mirror_repair_reference(patch, inner, deficit, ellipse, local_bg, p):
    """The flip repair as first written: the mirror sampled on the whole patch and the
    repaired blob's full intensity moments each round (the centroid is what counts)."""
    ex, ey, ax1, ax2, ang = ellipse
    c = np.array([ey, ex], float)
    local_r, local_c = np.mgrid[0 : patch.shape[0], 0 : patch.shape[1]]
    t = np.radians(ang)
    dx, dy = local_c - ex, local_r - ey
    xe = dx * np.cos(t) + dy * np.sin(t)
    ye = -dx * np.sin(t) + dy * np.cos(t)
    grown = (xe / (ax1 / 2 + p.flip_rim_px)) ** 2 + (ye / (ax2 / 2 + p.flip_rim_px)) ** 2 <= 1.0
    zone = ndi.binary_dilation(deficit, iterations=p.flip_zone_px) & grown
    meas = inner | ndi.binary_dilation(grown)
    for _ in range(int(p.flip_iterations)):
        mirrored = ndi.map_coordinates(patch, [2 * c[0] - local_r, 2 * c[1] - local_c], order=1, mode="nearest")
        repaired = np.where(zone & (mirrored > patch), mirrored, patch)
        w = (repaired - local_bg)[meas]
        mass = w.sum()
        if not np.isfinite(mass) or mass <= 0:
            return None
        cen = np.array([(w * local_r[meas]).sum() / mass, (w * local_c[meas]).sum() / mass])
        done = np.abs(cen - c).max() < p.flip_tolerance_px
        c = cen
        if done:
            break
    return c


def test_flip_repair_on_the_zone_equals_the_whole_patch(monkeypatch):
    """The flip repair samples the mirrored intensities on the damaged zone only; on every
    repair of bitten and clinical slices it gives the centre the whole-patch computation
    gives, bit for bit."""
    calls = []
    real = D._flip_repair
    monkeypatch.setattr(D, "_flip_repair", lambda *a: calls.append(a) or real(*a))
    for name, ks in (("bubbles", range(7)), ("clinical", range(0, 20, 2))):
        ph = phantom.render(phantom.load_scenario(name), seed=0)
        for k in ks:
            detect_slice(ph.volume.voxels[k], ph.volume.pixel_spacing_mm, 3.0, "flip")
    monkeypatch.undo()
    assert len(calls) >= 5
    for patch, inner, deficit, ellipse, local_bg, p in calls:
        got, ref = D._flip_repair(patch, inner, deficit, ellipse, local_bg, p), _mirror_repair_reference(
            patch, inner, deficit, ellipse, local_bg, p)
        assert (got is None and ref is None) or np.array_equal(got, ref)


def test_ranked_blob_equals_dataclasses_replace():
    """rank_detections' copy of a blob with its continuity and likelihood is the Blob
    dataclasses.replace makes (every field), the original unchanged and still frozen."""
    b = Blob(np.array([1.0, 2.0]), np.array([1.5, 2.5]), 28.0, 3.0, 4.0, np.array([3.2, 3.0]), 10.0, score=0.7,
             solidity=0.95, split=True)
    ref, got = replace(b, continuity=0.25, likelihood=0.6), D._ranked(b, 0.25, 0.6)
    assert type(got) is Blob and np.isnan(b.continuity) and b.likelihood == 1.0
    for f in dataclasses.fields(Blob):
        x, y = getattr(ref, f.name), getattr(got, f.name)
        assert x is y or x == y, f.name
    with pytest.raises(dataclasses.FrozenInstanceError):
        got.score = 0.0


def test_norm_and_unit_equal_numpy():
    """The continuity links' norm and [0, 1] clip equal np.linalg.norm and np.clip bit for
    bit (NaN kept)."""
    rng = np.random.default_rng(5)
    for shape in ((6, 3), (4, 9, 3), (0, 3), (2, 0, 3)):
        v = rng.normal(size=shape) * 10
        assert np.array_equal(D._norm(v), np.linalg.norm(v, axis=-1))
    x = np.concatenate([rng.normal(size=50), [np.nan, np.inf, -np.inf, 0.0, 1.0]])
    assert np.array_equal(D._unit(x), np.clip(x, 0.0, 1.0), equal_nan=True)


# ----------------------------------------------------------------- issue 21 (detfast): more fast paths held to what they replace
def test_scale_equals_the_partition_at_the_quantile():
    """The slice's intensity scale (from the negated samples when a quarter of them are
    zeros) is the value ``np.partition`` puts at index ``int(q (n - 1))`` of the
    subsampled contrast, bit for bit: on masked slices (thousands of exact zeros), values
    tied at the top, signed, integer-valued and tiny arrays."""
    rng = np.random.default_rng(21)
    arrays = [rng.normal(size=(256, 256)).astype(np.float32), np.zeros((64, 64), np.float32),
              np.where(rng.random((256, 256)) < 0.7, 0.0, rng.random((256, 256))).astype(np.float32),
              np.where(rng.random((256, 256)) < 0.7, 0.0, rng.normal(size=(256, 256))).astype(np.float32),
              np.where(rng.random((256, 256)) < 0.9, 1.0, rng.random((256, 256))).astype(np.float32),
              rng.integers(-3, 4, (100, 120)).astype(np.float32), rng.normal(size=(3, 3))]
    for a in arrays:
        for q in (0.999, 0.5, 0.1587, 0.9):
            sub = D._subsample(a).ravel()
            k = int(q * (sub.size - 1))
            ref = float(np.partition(sub, k)[k])
            got = D._scale(a, q)
            assert got == ref and np.signbit(got) == np.signbit(ref)


def test_label_image_equals_drawing_every_candidate_in_order(several_slices):
    """The label image drawn from the batch for whole components and one by one for the
    other candidates (parts, joins) is the image of drawing every candidate one by one in
    order (later over earlier), also when a candidate overlaps one drawn before it."""
    p = DetectionParams()
    n_mixed = 0
    cases = []
    mixed = []  # slices whose candidates are whole components and parts (sections run together)
    for name, ks in (("clinical", (3, 4)), ("partial", (2, 3))):
        vol = phantom.render(phantom.load_scenario(name), seed=1).volume
        mixed += [(vol.voxels[k], vol.pixel_spacing_mm) for k in ks]
    for img, spacing in list(several_slices) + mixed:
        g, maps, comps, regions, batch = _stages_to_regions(img, spacing, "flip", p)
        cases.append((regions, comps, batch, maps))
        if regions and any(reg.comp < 0 for reg in regions):
            # The same candidates with a whole one copied in front as a part: it overlaps.
            whole = next((reg for reg in regions if reg.comp >= 0), None)
            if whole is not None:
                cases.append(([replace(whole, comp=-1)] + regions, comps, batch, maps))
    for regions, comps, batch, maps in cases:
        ref = np.zeros(maps.contrast.shape, np.int32)
        assert D._label_loop(ref, regions, range(1, len(regions) + 1), maps, p)
        got = D._label_image(regions, comps, batch, maps, p)
        assert got.dtype == ref.dtype and np.array_equal(got, ref)
        n_mixed += bool(regions) and any(reg.comp < 0 for reg in regions) and any(reg.comp >= 0 for reg in regions)
    assert n_mixed >= 2  # the mixed path (and its overlap fallback) ran


def _same_detections(a: SliceDetections, b: SliceDetections) -> bool:
    """Every field of two SliceDetections equal (arrays bit for bit, NaN equal to NaN)."""
    def same(x, y):
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            return (isinstance(x, np.ndarray) and isinstance(y, np.ndarray) and x.dtype == y.dtype
                    and x.shape == y.shape and np.array_equal(x, y, equal_nan=True))
        if dataclasses.is_dataclass(x) and not isinstance(x, DetectionParams):
            return type(x) is type(y) and all(same(getattr(x, f.name), getattr(y, f.name)) for f in dataclasses.fields(x))
        if isinstance(x, (list, tuple)):
            return type(x) is type(y) and len(x) == len(y) and all(same(u, v) for u, v in zip(x, y))
        if isinstance(x, float) and isinstance(y, float) and x != x:
            return y != y
        return type(x) is type(y) and x == y
    return same(a, b)


def test_slices_measured_together_equal_each_alone():
    """The candidate stages of several slices run on one mosaic (what detect_volume does)
    give each slice exactly what detect_slice gives it alone: blobs, rejections (and their
    order), levels; over more slices than one batch holds, with blank slices, slices
    without candidates and slices of another dtype and shape in the same call."""
    clin = phantom.render(phantom.load_scenario("clinical"), seed=1).volume
    bub = phantom.render(phantom.load_scenario("bubbles"), seed=0).volume
    images = [clin.voxels[k] for k in range(0, 20, 2)]
    images[3] = np.zeros_like(images[3])  # a masked-out slice
    images.insert(5, np.full(images[0].shape, 7.0, np.float32))  # no scale: no candidates
    images.insert(7, bub.voxels[2].astype(np.float64))  # another dtype ...
    images.insert(8, np.ascontiguousarray(clin.voxels[5][:200, 20:]))  # ... and shape
    assert sum(img.size for img in images) > 2 * D._BATCH_PIXELS  # three batches or more
    for cm in ("flip", "centroid"):
        together = D._detect_many(images, clin.pixel_spacing_mm, 3.0, cm, D._DEFAULT_PARAMS)
        alone = [detect_slice(img, clin.pixel_spacing_mm, 3.0, cm) for img in images]
        assert len(together) == len(alone)
        for a, b in zip(together, alone):
            assert _same_detections(a, b)
        assert sum(len(d.blobs) for d in together) > 50 and sum(len(d.rejected) for d in together) > 20
    # detect_volume's blobs before ranking are these (the same continuity, the same order).
    dets = detect_volume(clin, 3.0, "flip")
    wide = replace(DetectionParams(), max_candidates=2 * DetectionParams().max_candidates)
    ref = {k: replace(detect_slice(clin.voxels[k], clin.pixel_spacing_mm, 3.0, "flip", params=wide), params=DetectionParams())
           for k in range(clin.n_slices)}
    ranked = rank_detections(ref, continuity_scores(ref, clin, 3.0), DetectionParams().max_candidates)
    assert dets.keys() == ranked.keys() and all(_same_detections(dets[k], ranked[k]) for k in dets)


def test_new_blob_equals_the_dataclass_constructor():
    """_new_blob (the blob's __dict__ filled in field order) is the Blob its dataclass
    constructor makes from the same values: every field, its order, still frozen."""
    values = (np.array([1.0, 2.0]), np.array([1.5, 2.5]), 28.0, 3.0, 4.0, np.array([3.2, 3.0]), 10.0, True, 0.2,
              (1, 2, 3, 4), np.eye(2), 0.7, float("nan"), 9.0, np.array([3.1, 2.9]), 0.95, True, False, 0.7)
    ref, got = Blob(*values), D._new_blob(*values)
    assert type(got) is Blob and list(vars(got)) == list(vars(ref)) == [f.name for f in dataclasses.fields(Blob)]
    for f in dataclasses.fields(Blob):
        x, y = getattr(ref, f.name), getattr(got, f.name)
        assert x is y or x == y or (x != x and y != y), f.name
    with pytest.raises(dataclasses.FrozenInstanceError):
        got.score = 0.0
