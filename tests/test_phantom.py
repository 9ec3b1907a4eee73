"""Tests of the synthetic phantom generator (zframe.phantom, ``zframe phantom``).

Every expectation is computed independently of the renderer: crossings from the truth
pose and plane, volumes from cylinder geometry, voxel shares from an adaptive 1-D
quadrature of the circle / pixel overlap, geometry from pydicom, SimpleITK and nibabel.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import integrate, ndimage
from scipy.spatial.transform import Rotation

from zframe import phantom as P
from zframe.cli import main as cli_main
from zframe.errors import InputError

SIGNAL = 1000.0


def clean(name="paper", **kw):
    """A scenario with noise, blur and shading off (unless overridden)."""
    base = {"snr": None, "psf_fwhm_mm": 0.0, "coil_shading": 0.0}
    base.update(kw)
    return P.load_scenario(name, **base)


def blobs(img, thresh):
    """Connected components of ``img > thresh`` (8-connectivity)."""
    return ndimage.label(img > thresh, structure=np.ones((3, 3)))


def tube_measures(ph, k, i, contrast, floor=0.0):
    """Centroid (r, c) and sum of the background-subtracted component holding the truth
    crossing of tube ``i`` in slice ``k``; ``None`` if that component also holds
    another tube's crossing or touches the image border (then the tube cannot be
    measured alone)."""
    _, rc = ph.crossings()
    img = ph.volume.voxels[k].astype(np.float64) - floor
    lab, _ = blobs(img, 1e-4 * contrast)
    r, c = np.round(rc[k, i]).astype(int)
    target = lab[r, c]
    assert target > 0, f"no signal at the truth crossing of {ph.frame.tubes[i].name}, slice {k}"
    for j in range(len(ph.frame.tubes)):
        if j != i and np.isfinite(rc[k, j, 0]):
            rj, cj = np.round(rc[k, j]).astype(int)
            if 0 <= rj < img.shape[0] and 0 <= cj < img.shape[1] and lab[rj, cj] == target:
                return None
    inside = lab == target
    if inside[0].any() or inside[-1].any() or inside[:, 0].any() or inside[:, -1].any():
        return None  # cut by the image border
    w = np.where(inside, img, 0.0)
    rr, cc = np.indices(img.shape)
    s = w.sum()
    return np.array([(w * rr).sum() / s, (w * cc).sum() / s]), s / contrast


def expected_volume_mm3(truth, tube, thickness):
    """Fluid volume of an infinite cylinder in a slab: pi R^2 T / |cos(axis, normal)|."""
    rot = np.array(truth["frame_to_lps"])[:3, :3]
    d = rot @ tube.direction
    n = np.array(truth["geometry"]["normal"])
    return math.pi * tube.radius_mm**2 * thickness / abs(d @ n)


def pose_matrix(rotvec_deg=(0, 0, 0), t=(0, 0, 0)):
    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    m[:3, 3] = t
    return m.tolist()


# ----------------------------------------------------------------------------- physics

PARALLEL_CASES = {
    # axis-aligned pose, sub-pixel offset so the tubes do not sit on pixel corners
    "axis-aligned": {"frame_to_lps": pose_matrix((0, 0, 0), (0.137, -0.261, 0.4))},
    "tilted-explicit": {"frame_to_lps": pose_matrix((7.0, -5.0, 12.0), (1.3, -2.2, 0.7))},
    "random-tilt": {"max_tilt_deg": 10.0},
    # background + PSF: background-subtracted, blur preserves centroid and sum
    "background+psf": {"background": 300.0, "psf_fwhm_mm": 0.8},
}


@pytest.mark.parametrize("case", list(PARALLEL_CASES))
def test_parallel_tube_centroid_and_volume(case):
    kw = PARALLEL_CASES[case]
    ph = P.render(clean(**kw), seed=5)
    floor = kw.get("background", 0.0)
    contrast = SIGNAL - floor
    sr, sc = ph.volume.pixel_spacing_mm
    t = ph.volume.slice_thickness_mm
    _, rc = ph.crossings()
    checked = 0
    for k in range(ph.volume.n_slices):
        for i, tube in enumerate(ph.frame.tubes):
            if not tube.is_parallel:
                continue
            got = tube_measures(ph, k, i, contrast, floor)
            assert got is not None
            centroid, frac_sum = got
            assert np.abs(centroid - rc[k, i]).max() < 0.01, (
                case,
                k,
                tube.name,
                centroid - rc[k, i],
            )
            volume = frac_sum * sr * sc * t
            expected = expected_volume_mm3(ph.truth, tube, t)
            assert volume == pytest.approx(expected, rel=0.01), (case, k, tube.name)
            checked += 1
    assert checked == 4 * ph.volume.n_slices


@pytest.mark.parametrize("name,seed", [("paper", 11), ("oblique", 4)])
def test_diagonal_tube_centroid_and_volume(name, seed):
    # "oblique": oblique slab, anisotropic pixels, rows != cols, Gaussian-edged profile.
    ph = P.render(clean(name), seed=seed)
    sr, sc = ph.volume.pixel_spacing_mm
    t = ph.volume.slice_thickness_mm
    _, rc = ph.crossings()
    checked = 0
    for k in range(ph.volume.n_slices):
        for i, tube in enumerate(ph.frame.tubes):
            if tube.is_parallel:
                continue
            got = tube_measures(ph, k, i, SIGNAL)
            if got is None:  # touches a neighbour in this slice: not measurable alone
                continue
            centroid, frac_sum = got
            assert np.abs(centroid - rc[k, i]).max() < 0.02, (k, tube.name, centroid - rc[k, i])
            assert frac_sum * sr * sc * t == pytest.approx(
                expected_volume_mm3(ph.truth, tube, t), rel=0.01
            )
            checked += 1
    assert checked >= 3 * ph.volume.n_slices - 2


def circle_pixel_share(cx, cy, radius, x0, x1, y0, y1):
    """Area of a disc inside the rectangle [x0,x1]x[y0,y1] over the rectangle's area."""

    def chord(y):
        h = radius * radius - (y - cy) ** 2
        if h <= 0:
            return 0.0
        s = math.sqrt(h)
        return max(0.0, min(x1, cx + s) - max(x0, cx - s))

    lo, hi = max(y0, cy - radius), min(y1, cy + radius)
    if hi <= lo:
        return 0.0
    pts = [p for p in (cy - radius, cy + radius) if lo < p < hi] or None
    area = integrate.quad(chord, lo, hi, points=pts, epsabs=1e-12, epsrel=1e-10, limit=200)[0]
    return area / ((x1 - x0) * (y1 - y0))


def test_voxel_values_are_area_fractions():
    # A tube perpendicular to the slices: every voxel is the share of its pixel covered
    # by the disc, whatever the slice profile sampling. Anisotropic pixels on purpose.
    sc = clean(
        frame_to_lps=pose_matrix((0, 0, 0), (0.137, -0.261, 0.4)),
        n_slices=1,
        pixel_spacing_mm=(0.55, 0.4),
    )
    ph = P.render(sc, 0)
    vol = ph.volume
    srow, scol = vol.pixel_spacing_mm
    cx, cy = -30 + 0.137, -30 - 0.261  # tube P7 axis, LPS
    r, c = np.round(vol.lps_to_pixel(0, [cx, cy, 0.0])).astype(int)
    errs = []
    for rr in range(r - 9, r + 10):
        for cc in range(c - 10, c + 11):
            p = vol.pixel_to_lps(0, rr, cc)
            exact = circle_pixel_share(
                cx, cy, 3.0, p[0] - scol / 2, p[0] + scol / 2, p[1] - srow / 2, p[1] + srow / 2
            )
            errs.append(vol.voxels[0, rr, cc] / SIGNAL - exact)
    errs = np.abs(errs)
    # Measured with the default 16 sub-rows: worst voxel (where the disc edge is
    # tangent to the rows) ~1e-2, typical 1e-4.
    assert errs.max() < 0.015
    assert errs.mean() < 5e-4


def test_tube_end_inside_slab_is_integrated_exactly():
    # Slab [28, 31] mm along LPS z; the parallel tubes end at z = 30 -> 2/3 filled.
    sc = clean(frame_to_lps=pose_matrix(), n_slices=1, slab_offset_mm=29.5)
    ph = P.render(sc, 0)
    v = ph.volume.voxels[0] / SIGNAL
    r, c = np.round(ph.volume.lps_to_pixel(0, [-30.0, -30.0, 30.0])).astype(int)  # P7 end
    assert np.allclose(v[r - 3 : r + 3, c - 3 : c + 3], 2.0 / 3.0, atol=1e-6)
    fills = {t["tube"]: t["fill"] for t in ph.truth["crossings"][0]["tubes"]}
    assert fills["P7"] == pytest.approx(2.0 / 3.0, abs=2e-3)


def test_gaussian_profile_normalised():
    # Deep inside a perpendicular tube a voxel is full (1), and the slab volume is R^2 pi T.
    sc = clean(
        frame_to_lps=pose_matrix((0, 0, 0), (0.2, 0.1, 0.0)),
        n_slices=1,
        slice_profile="gaussian",
        profile_edge_mm=1.0,
    )
    ph = P.render(sc, 0)
    _, rc = ph.crossings()
    r, c = np.round(rc[0, 0]).astype(int)
    assert ph.volume.voxels[0, r, c] / SIGNAL == pytest.approx(1.0, abs=1e-5)
    _, frac_sum = tube_measures(ph, 0, 0, SIGNAL)
    assert frac_sum * 0.25 * 3.0 == pytest.approx(math.pi * 9 * 3.0, rel=0.005)


def test_sampling_convergence():
    # Default sampling is within 0.02 of a 4x finer render in every voxel.
    fine = P.render(clean(subrows=64, subplanes=64), 2).volume.voxels / SIGNAL
    default = P.render(clean(), 2).volume.voxels / SIGNAL
    err = np.abs(default - fine)
    assert err.max() < 0.02
    assert err[fine > 0].mean() < 1e-3


def test_noise_is_rician_at_stated_snr():
    sc = P.load_scenario(
        "paper",
        snr=10.0,
        psf_fwhm_mm=0.0,
        coil_shading=0.0,
        frame_to_lps=pose_matrix((0, 0, 0), (0.2, 0.1, 0.0)),
    )
    ph = P.render(sc, 1)
    v = ph.volume.voxels.astype(np.float64)
    sigma = SIGNAL / 10.0
    assert ph.truth["noise_sigma"] == pytest.approx(sigma)
    air = v[:, :40, :40]  # no fluid there: Rayleigh, mean sigma * sqrt(pi / 2)
    assert air.mean() == pytest.approx(sigma * math.sqrt(math.pi / 2), rel=0.03)
    _, rc = ph.crossings()
    r, c = np.round(rc[3, 0]).astype(int)
    inside = v[:, r - 2 : r + 3, c - 2 : c + 3]  # full voxels: ~Gaussian around S
    assert inside.std() == pytest.approx(sigma, rel=0.2)
    assert inside.mean() == pytest.approx(SIGNAL, rel=0.03)


def test_coil_shading_is_smooth_and_bounded():
    sc = P.load_scenario("paper", snr=None, psf_fwhm_mm=0.0, coil_shading=0.3, background=500.0)
    v = P.render(sc, 3).volume.voxels / 500.0
    far = v[:, :20, :]  # tissue only: shading itself
    assert far.min() >= 0.7 - 1e-6 and far.max() <= 1.3 + 1e-6
    assert far.max() - far.min() > 0.01  # it is there
    assert np.abs(np.diff(v[3, 5, :])).max() < 0.01  # smooth


# ----------------------------------------------------------------------------- content


def _bubble_shift(gravity):
    sc = clean(
        "bubbles",
        gravity_lps=gravity,
        bubbles=[{"tube": "P1", "at": 0.5, "radius_mm": 2.0}],
        frame_to_lps=pose_matrix((4.0, 3.0, 8.0), (0.3, 0.2, 0.1)),
    )
    ph = P.render(sc, 0)
    ref = P.render(sc.replace(bubbles=[]), 0)
    i = ph.frame.tube_names.index("P1")
    lost = []
    shifts = []
    for k in range(ph.volume.n_slices):
        c_b, s_b = tube_measures(ph, k, i, SIGNAL)
        c_0, s_0 = tube_measures(ref, k, i, SIGNAL)
        lost.append(s_0 - s_b)
        shifts.append((c_b - c_0, s_0 - s_b))
    k = int(np.argmax(lost))
    drc = shifts[k][0]
    # pixel shift -> LPS direction
    d_lps = (
        drc[0] * ph.volume.pixel_spacing_mm[0] * ph.volume.col_dir
        + drc[1] * ph.volume.pixel_spacing_mm[1] * ph.volume.row_dir
    )
    return ph, d_lps, np.sum(lost)


@pytest.mark.parametrize("gravity", [(0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, -1.0, 0.0)])
def test_bubble_floats_against_gravity(gravity):
    ph, d_lps, lost_px = _bubble_shift(gravity)
    g = np.array(gravity)
    # The air sits on the anti-gravity side, so the fluid centroid moves along gravity.
    assert d_lps @ g > 0.05, d_lps
    assert abs(d_lps @ g) > 3 * np.linalg.norm(d_lps - (d_lps @ g) * g)
    # The lost fluid is the bubble's volume (sphere, r = 2 mm, inside the slab stack).
    sr, sc = ph.volume.pixel_spacing_mm
    assert lost_px * sr * sc * ph.volume.slice_thickness_mm == pytest.approx(
        4 / 3 * math.pi * 8, rel=0.01
    )
    # truth: centre moved from the axis by R - r toward -gravity (perpendicular to the tube)
    b = ph.truth["bubbles"][0]
    tube = ph.truth["tubes"][0]
    a, e = np.array(tube["start_lps"]), np.array(tube["end_lps"])
    d = (e - a) / np.linalg.norm(e - a)
    w = np.array(b["centre_lps"]) - a
    off = w - (w @ d) * d
    assert np.linalg.norm(off) == pytest.approx(1.0, abs=1e-9)
    up = -g - (-g @ d) * d
    assert off @ up / np.linalg.norm(up) == pytest.approx(1.0, abs=1e-9)


def test_missing_tube_is_absent():
    sc = clean(missing_tubes=["P6"])
    ph = P.render(sc, 2)
    full = P.render(sc.replace(missing_tubes=[]), 2)
    i = ph.frame.tube_names.index("P6")
    _, rc_full = full.crossings()
    for k, row in enumerate(ph.truth["crossings"]):
        assert row["tubes"][i]["status"] == "missing" and row["tubes"][i]["lps"] is None
        r, c = np.round(rc_full[k, i]).astype(int)
        assert full.volume.voxels[k, r, c] > 0.9 * SIGNAL  # it would be there...
        assert np.all(ph.volume.voxels[k, r - 8 : r + 9, c - 8 : c + 9] == 0.0)  # ...but is not
        # the other tubes are unchanged: the images differ only around P6
        diff = np.argwhere(full.volume.voxels[k] != ph.volume.voxels[k])
        assert len(diff) > 50
        assert np.abs(diff - rc_full[k, i]).max() < 14


def test_partial_scenario_has_slices_without_some_tubes():
    ph = P.render(clean("partial"), 3)
    status = [[t["status"] for t in row["tubes"]] for row in ph.truth["crossings"]]
    n_ok = [s.count("ok") for s in status]
    assert max(n_ok) >= 6 and min(n_ok) <= 3  # slab runs past the tube ends
    assert all(s[6] == "missing" for s in status)  # P7
    # Wherever the truth says the centre plane is beyond a tube's end, the image holds
    # at most a sliver of that tube, and "fill" says how much: checked against renders
    # holding that one tube only.
    sr, sc = ph.volume.pixel_spacing_mm
    t_mm = ph.volume.slice_thickness_mm
    names = ph.frame.tube_names
    for i, name in enumerate(names[:6]):
        alone = P.render(ph.scenario.replace(missing_tubes=[n for n in names if n != name]), 3)
        full = expected_volume_mm3(ph.truth, ph.frame.tubes[i], t_mm)
        for k, row in enumerate(ph.truth["crossings"]):
            t = row["tubes"][i]
            measured = alone.volume.voxels[k].sum() / SIGNAL * sr * sc * t_mm / full
            assert t["fill"] == pytest.approx(measured, abs=1e-3)
            if t["status"] == "beyond_tube_end":
                assert measured < 0.5
            else:
                assert t["status"] == "ok" and measured > 0.4
    # P3 is filled only up to 45 mm: its truth stops below that.
    p3 = [row["tubes"][2] for row in ph.truth["crossings"]]
    assert all(t["axial_mm"] <= 45.0 for t in p3 if t["status"] == "ok")
    assert any(t["status"] == "beyond_tube_end" and t["axial_mm"] < 60.0 for t in p3)


def test_distractor_rendered_where_declared():
    sc = clean("low-snr", background=0.0, frame_to_lps=pose_matrix((3, 0, 0), (1, 2, 0)))
    ph = P.render(sc, 0)
    d = ph.truth["distractors"][0]
    centre = np.array(d["centre_lps"])
    k = int(np.argmin(np.abs(ph.volume.slice_positions_mm - centre @ ph.volume.normal)))
    r, c = np.round(ph.volume.lps_to_pixel(k, centre)).astype(int)
    assert ph.volume.voxels[k, r, c] == pytest.approx(0.9 * SIGNAL, rel=1e-3)


# ----------------------------------------------------------------------------- geometry / IO


def _voxel_centre_lps(truth, k, r, c):
    g = truth["geometry"]
    sr, sc = g["pixel_spacing_mm"]
    return (
        np.array(g["origins_lps"][k])
        + c * sc * np.array(g["row_dir"])
        + r * sr * np.array(g["col_dir"])
    )


def test_truth_crossings_lie_on_tube_axes_and_planes():
    ph = P.render("oblique", 7)
    lps, rc = ph.crossings()
    n = ph.volume.normal
    for k in range(ph.volume.n_slices):
        for i, t in enumerate(ph.truth["tubes"]):
            a, e = np.array(t["start_lps"]), np.array(t["end_lps"])
            p = lps[k, i]
            assert np.isfinite(p).all()
            assert abs((p - ph.volume.origins_lps[k]) @ n) < 1e-9  # on the centre plane
            d = (e - a) / np.linalg.norm(e - a)
            w = p - a
            assert np.linalg.norm(w - (w @ d) * d) < 1e-9  # on the axis
            assert np.allclose(ph.volume.pixel_to_lps(k, *rc[k, i]), p, atol=1e-9)


def test_dicom_series_geometry_pydicom_simpleitk_nibabel(tmp_path, sitk):
    nib = pytest.importorskip("nibabel")
    from zframe import io

    ph = P.render("oblique", 7)
    assert ph.volume.shape[1] != ph.volume.shape[2]
    assert abs(ph.volume.normal[2]) < 0.999  # really oblique
    paths = P.write_phantom(ph, tmp_path / "out", nifti=True)
    truth = json.loads(paths["truth"].read_text())
    g = truth["geometry"]
    vol = io.load(tmp_path / "out" / "dicom")
    # pydicom (zframe.io): geometry and values
    assert vol.shape == ph.volume.shape
    assert np.allclose(vol.origins_lps, g["origins_lps"], atol=1e-6)
    assert np.allclose(vol.row_dir, g["row_dir"], atol=1e-9)
    assert np.allclose(vol.col_dir, g["col_dir"], atol=1e-9)
    assert np.allclose(vol.pixel_spacing_mm, g["pixel_spacing_mm"])
    quantum = (ph.volume.voxels.max() - min(ph.volume.voxels.min(), 0)) / 65000
    assert np.abs(vol.voxels - ph.volume.voxels).max() <= quantum
    # SimpleITK (GDCM): its own file sort and geometry
    reader = sitk.ImageSeriesReader()
    files = reader.GetGDCMSeriesFileNames(str(tmp_path / "out" / "dicom"))
    assert len(files) == ph.volume.n_slices
    img = sitk.ReadImage(files)
    assert img.GetSize() == (g["cols"], g["rows"], g["n_slices"])
    arr = sitk.GetArrayFromImage(img)  # (k, r, c)
    assert np.abs(arr - ph.volume.voxels).max() <= quantum * 1.01
    rng = np.random.default_rng(0)
    for _ in range(8):
        k, r, c = (int(rng.integers(0, n)) for n in (g["n_slices"], g["rows"], g["cols"]))
        p_sitk = np.array(
            img.TransformIndexToPhysicalPoint((c, r, k))
        )  # ITK order: (col, row, slice)
        assert np.allclose(p_sitk, vol.pixel_to_lps(k, r, c), atol=1e-4)
        assert np.allclose(p_sitk, _voxel_centre_lps(truth, k, r, c), atol=1e-4)
    for k, row in enumerate(truth["crossings"]):
        for t in row["tubes"]:
            r, c = t["pixel_rc"]
            p = np.array(img.TransformContinuousIndexToPhysicalPoint((c, r, float(k))))
            assert np.allclose(p, t["lps"], atol=1e-4)
    # nibabel: RAS world of the NIfTI file, back to LPS
    nii = nib.load(str(paths["nifti"]))
    ijk_to_lps = np.diag([-1.0, -1.0, 1.0, 1.0]) @ nii.affine
    for k, r, c in [(0, 0, 0), (4, 239, 319), (2, 17, 250)]:
        assert np.allclose(
            (ijk_to_lps @ [c, r, k, 1])[:3], _voxel_centre_lps(truth, k, r, c), atol=1e-4
        )
    assert np.allclose(np.asarray(nii.dataobj).transpose(2, 1, 0), ph.volume.voxels, atol=1e-3)


def test_same_seed_same_bytes_different_seed_different_noise(tmp_path):
    sc = P.load_scenario("paper")
    a, b = P.render(sc, 42), P.render(sc, 42)
    assert a.volume.voxels.tobytes() == b.volume.voxels.tobytes()
    assert a.truth == b.truth
    fixed = sc.replace(frame_to_lps=a.truth["frame_to_lps"])
    x, y = P.render(fixed, 1), P.render(fixed, 2)
    geometry = ("tube", "lps", "pixel_rc", "axial_mm", "fill", "status")

    def where(ph):  # the crossings' geometry (cnr/snr follow the seed's shading direction)
        return [[{k: t[k] for k in geometry} for t in row["tubes"]] for row in ph.truth["crossings"]]

    assert where(x) == where(y)  # same pose...
    diff = x.volume.voxels - y.volume.voxels
    assert np.abs(diff).mean() > 0.5 * SIGNAL / sc.snr  # ...different noise
    # and the files: identical pixel data for the same seed
    pa = P.write_phantom(a, tmp_path / "a")
    pb = P.write_phantom(b, tmp_path / "b")
    import pydicom

    for fa, fb in zip(pa["dicom"], pb["dicom"]):
        assert pydicom.dcmread(fa).PixelData == pydicom.dcmread(fb).PixelData
        assert fa.read_bytes() == fb.read_bytes()


def test_random_pose_within_ranges():
    sc = P.load_scenario("paper")
    for seed in range(30):
        ph = P.render(sc.replace(snr=None), seed)
        rot = np.array(ph.truth["frame_to_lps"])[:3, :3]
        z = rot[:, 2]
        assert math.degrees(math.acos(min(1.0, z[2]))) <= 10.0 + 1e-9  # +z superior, tilt
        lps, _ = ph.crossings()
        assert np.isfinite(lps).all()  # all 7 tubes in every slice
        off = np.array(ph.truth["pose"]["offset_lps_mm"])
        assert np.all(np.abs(off) <= np.array(sc.offset_mm) + 1e-12)


# ----------------------------------------------------------------------------- scenarios


def test_shipped_scenarios_load_and_render():
    names = P.available_scenarios()
    assert {"paper", "bubbles", "low-snr", "oblique", "partial", "wide", "clinical"} <= set(names)
    for name in names:
        sc = P.load_scenario(name, rows=64, cols=64, n_slices=2)
        ph = P.render(sc, 0)
        assert ph.volume.shape == (2, 64, 64)
        assert ph.truth["scenario"]["name"] == name


def test_scenario_errors_name_the_key(tmp_path):
    with pytest.raises(InputError, match="'snrr'"):
        P.load_scenario("paper", snrr=3)
    f = tmp_path / "s.json"
    f.write_text(json.dumps({"frame": "z001", "slice_thicknes_mm": 2}))
    with pytest.raises(InputError, match="slice_thicknes_mm"):
        P.load_scenario(f)
    f.write_text(json.dumps({"frame": "z001", "n_slices": 3, "snr": None}))
    sc = P.load_scenario(f)
    assert sc.n_slices == 3 and sc.snr is None and sc.name == "s"
    with pytest.raises(InputError, match="unknown scenario 'nope'"):
        P.load_scenario("nope")
    with pytest.raises(InputError, match="pixel_spacing_mm"):
        P.load_scenario("paper", pixel_spacing_mm=[0.5])
    with pytest.raises(InputError, match="exceeds the tube radius"):
        P.render(P.load_scenario("paper", bubbles=[{"tube": "P1", "at": 0.5, "radius_mm": 4}]), 0)
    with pytest.raises(InputError, match="unknown tube 'P9'"):
        P.render(P.load_scenario("paper", missing_tubes=["P9"]), 0)


# ----------------------------------------------------------------------------- CLI


def _tree_digest(folder: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        h.update(str(p.relative_to(folder)).encode())
        if p.is_file():
            h.update(p.read_bytes())
            h.update(str(p.stat().st_mtime_ns).encode())
    return h.hexdigest()


def test_cli_phantom_writes_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "ph"
    assert cli_main(["phantom", str(out), "--scenario", "paper", "--seed", "3"]) == 0
    dicom = sorted((out / "dicom").glob("*.dcm"))
    assert len(dicom) == 7
    truth = json.loads((out / "truth.json").read_text())
    assert truth["seed"] == 3 and truth["frame"] == "z001"
    assert np.array(truth["frame_to_lps"]).shape == (4, 4)
    assert truth["crossings"][0]["tubes"][0]["lps"] is not None
    before = _tree_digest(out)
    capsys.readouterr()
    assert cli_main(["phantom", str(out), "--scenario", "paper", "--seed", "3"]) == 2
    assert "--force" in capsys.readouterr().err
    assert _tree_digest(out) == before
    # --force with overrides replaces the phantom
    assert (
        cli_main(
            [
                "phantom",
                str(out),
                "--seed",
                "4",
                "--slices",
                "5",
                "--no-noise",
                "--pixel",
                "0.7",
                "--nifti",
                "--force",
            ]
        )
        == 0
    )
    truth = json.loads((out / "truth.json").read_text())
    assert truth["seed"] == 4 and truth["scenario"]["snr"] is None
    assert truth["scenario"]["pixel_spacing_mm"] == [0.7, 0.7]
    assert len(list((out / "dicom").glob("*.dcm"))) == 5 and (out / "volume.nii.gz").is_file()
    # bad override: exit 2, named key
    assert cli_main(["phantom", str(tmp_path / "x"), "--set", "snrr=3"]) == 2
    assert "snrr" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


# ----------------------------------------------------------------------------- properties


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    rotvec=st.tuples(*[st.floats(-12.0, 12.0)] * 2, st.floats(-180.0, 180.0)),
    shift=st.tuples(*[st.floats(-3.0, 3.0)] * 3),
    oblique=st.tuples(*[st.floats(-15.0, 15.0)] * 3),
    pixel=st.tuples(st.floats(0.35, 0.8), st.floats(0.35, 0.8)),
    thickness=st.floats(1.0, 5.0),
    profile=st.sampled_from(["rect", "gaussian"]),
)
def test_any_pose_and_plane_centroid_and_volume(rotvec, shift, oblique, pixel, thickness, profile):
    # Parallel tubes in any pose, any oblique plane, any pixel / slice size: the
    # intensity centroid is the centre-plane crossing and the volume pi R^2 T / |cos|.
    # The diagonals are left out: at the largest combined tilts (about 27 deg) and 5 mm
    # slices their sections reach the corner tubes' (e.g. rotvec (-10, -12, 0), oblique
    # (7, 15, 0)), and a blob holding two tubes cannot be measured alone.
    sc = clean(
        missing_tubes=["P2", "P4", "P6"],
        frame_to_lps=pose_matrix(rotvec, shift),
        oblique_deg=oblique,
        pixel_spacing_mm=pixel,
        slice_thickness_mm=thickness,
        slice_profile=profile,
        profile_edge_mm=0.8,
        n_slices=1,
        rows=math.ceil(110 / pixel[0]),  # 110 mm field of view: the whole frame
        cols=math.ceil(110 / pixel[1]),
    )
    ph = P.render(sc, 0)
    sr, sc_ = ph.volume.pixel_spacing_mm
    _, rc = ph.crossings()
    checked = 0
    for i, tube in enumerate(ph.frame.tubes):
        if not tube.is_parallel:
            continue
        got = tube_measures(ph, 0, i, SIGNAL)
        assert got is not None
        centroid, frac_sum = got
        assert np.abs(centroid - rc[0, i]).max() < 0.01
        assert frac_sum * sr * sc_ * thickness == pytest.approx(
            expected_volume_mm3(ph.truth, tube, thickness), rel=0.01
        )
        checked += 1
    assert checked == 4


def test_tubes_in_the_slice_plane_and_outside_the_image():
    # Sagittal slices: the parallel tubes lie in the plane (no crossing, status says so)
    # and are rendered as bands; a slice through the axis is full along it.
    sc = clean(orientation="sagittal", frame_to_lps=pose_matrix(), slab_offset_mm=30.0, n_slices=3)
    ph = P.render(sc, 0)
    statuses = [t["status"] for t in ph.truth["crossings"][1]["tubes"]]
    assert statuses.count("parallel_to_plane") == 6 and statuses[3] == "ok"  # only P4 crosses
    vol = ph.volume
    for z in (-20.0, 0.0, 20.0):
        r, c = vol.lps_to_pixel(1, [-30.0, -30.0, z])  # on P7's axis, x = -30 plane
        assert vol.voxels[1, round(r), round(c)] == pytest.approx(SIGNAL, abs=1e-3)
    # A field of view smaller than the frame: the truth says the tubes are outside.
    small = P.render(clean(rows=40, cols=40), 0)
    assert all(
        t["status"] == "outside_image" and t["lps"] is None
        for row in small.truth["crossings"]
        for t in row["tubes"]
    )


# ----------------------------------------------------------------------------- clinical


def _clinical(**kw):
    """A smaller clinical phantom: 200 x 200 (125 mm: the thighs' medial parts in view),
    10 slices from the inferior tube ends up; noise, falloff, shading, anatomy, air."""
    base = {"rows": 200, "cols": 200, "n_slices": 10, "slab_offset_mm": -23.0}
    base.update(kw)
    return P.load_scenario("clinical", **base)


def test_capsule_air_pocket_removes_its_volume_and_floats():
    # A capsule (cylinder r, length L, two half-spheres) inside P1, wholly in the slab
    # stack: the lost fluid is pi r^2 L + 4/3 pi r^3, and the fluid centroid in the
    # slices through it moves along gravity (the air sits against the upper wall).
    r, length = 2.2, 5.0
    sc = clean(
        frame_to_lps=pose_matrix((3.0, -2.0, 5.0), (0.2, 0.1, 0.3)),
        bubbles=[{"tube": "P1", "at": 0.5, "radius_mm": r, "length_mm": length}],
    )
    ph = P.render(sc, 0)
    ref = P.render(sc.replace(bubbles=[]), 0)
    sr, sc_ = ph.volume.pixel_spacing_mm
    t = ph.volume.slice_thickness_mm
    lost = (ref.volume.voxels - ph.volume.voxels).sum() / SIGNAL * sr * sc_ * t
    assert lost == pytest.approx(math.pi * r * r * length + 4 / 3 * math.pi * r**3, rel=0.005)
    k = ph.volume.n_slices // 2
    _, rc = ph.crossings()
    r, c = np.round(rc[k, 0]).astype(int)  # P1: the air covers its axis here

    def centroid(img):  # intensity centroid of a 10 mm window around P1
        w = img[k, r - 10 : r + 11, c - 10 : c + 11].astype(np.float64)
        rr, cc = np.indices(w.shape)
        return np.array([(w * rr).sum(), (w * cc).sum()]) / w.sum()

    drc = centroid(ph.volume.voxels) - centroid(ref.volume.voxels)
    d = drc[0] * sr * ph.volume.col_dir + drc[1] * sc_ * ph.volume.row_dir
    assert d[1] > 0.3 and abs(d[1]) > 5 * math.hypot(d[0], d[2])  # toward +y (gravity)
    assert ph.truth["bubbles"][0]["length_mm"] == length


@pytest.mark.parametrize("frame,end", [("z001", "bottom"), ("z001", "top"), ("z003", "top")])
def test_end_air_pockets_touch_the_chosen_end(frame, end):
    # z003's parallel tubes run from z = +35 down to z = -35 (start above end): "top"
    # is then the start point. Every pocket's far tip is at the fluid's end at the
    # chosen frame-z side, computed here from the truth geometry.
    sc = clean(frame=frame, rows=64, cols=64, n_slices=1,
               end_air={"end": end, "probability": 1.0, "length_mm": [2, 6]})
    ph = P.render(sc, 4)
    pose = np.array(ph.truth["frame_to_lps"])
    to_frame = np.linalg.inv(pose)
    assert len(ph.truth["bubbles"]) == len(ph.frame.tubes)
    for b, tube in zip(ph.truth["bubbles"], ph.frame.tubes):
        assert b["tube"] == tube.name
        assert b["radius_mm"] < tube.radius_mm
        c = (to_frame @ np.append(b["centre_lps"], 1.0))[:3]
        # the two tips of the capsule's axis (it lies along the tube, off its axis)
        tips = [c + s * (b["length_mm"] / 2 + b["radius_mm"]) * tube.direction for s in (-1, 1)]
        tip = max(tips, key=lambda p: p[2]) if end == "top" else min(tips, key=lambda p: p[2])
        ends = [tube.start, tube.end]
        want = max(ends, key=lambda p: p[2]) if end == "top" else min(ends, key=lambda p: p[2])
        w = tip - want  # the tip lies in the end's cap plane, within the tube
        assert abs(w @ tube.direction) < 1e-9
        assert np.linalg.norm(w) == pytest.approx(tube.radius_mm - b["radius_mm"], abs=1e-9)


def test_clinical_visible_list_matches_a_direct_computation():
    # The truth's visible crossings, recomputed from renders: the tube's own contrast is
    # the largest difference between a noise-free, blur-free image and the same image
    # without that tube (shading x falloff x peak fluid share x (tube - tissue)); the
    # noise sigma is signal / snr; position, field of view and fill from the geometry.
    sc = _clinical(fov_centre_lps=[29.0, 0.0, 0.0])  # the x = -30 face at the image edge
    ph = P.render(sc, 3)
    sigma = sc.signal / sc.snr
    assert ph.truth["noise_sigma"] == pytest.approx(sigma)
    clean_sc = sc.replace(snr=None, psf_fwhm_mm=0.0)
    names = ph.frame.tube_names
    none = P.render(clean_sc.replace(missing_tubes=names), 3).volume.voxels.astype(np.float64)
    n_checked = n_visible = 0
    sr, sc_ = ph.volume.pixel_spacing_mm
    statuses = set()

    def in_view_of(rec):  # cross-section inside the image (radius 3 mm)
        r, c = rec["pixel_rc"]
        return 3 / sr - 0.5 <= r <= sc.rows - 0.5 - 3 / sr and 3 / sc_ - 0.5 <= c <= sc.cols - 0.5 - 3 / sc_
    for i, name in enumerate(names):
        # this tube alone (shared corners: its own share, not the clipped sum)
        alone = P.render(clean_sc.replace(missing_tubes=[x for x in names if x != name]), 3)
        diff = alone.volume.voxels - none
        tube = ph.frame.tubes[i]
        a, e = (np.array(ph.truth["tubes"][i][k]) for k in ("start_lps", "end_lps"))
        d = (e - a) / np.linalg.norm(e - a)
        for k, row in enumerate(ph.truth["crossings"]):
            rec = row["tubes"][i]
            statuses.add(rec["status"] if rec["status"] != "ok" else "ok" if in_view_of(rec) else "cut")
            o = ph.volume.origins_lps[k]
            n = ph.volume.normal
            t = (o - a) @ n / (d @ n)
            r, c = ph.volume.lps_to_pixel(k, a + t * d)
            lo, hi = ph.truth["tubes"][i]["fluid_range_mm"]
            in_view = (lo <= t <= hi and tube.radius_mm / sr - 0.5 <= r <= sc.rows - 0.5 - tube.radius_mm / sr
                       and tube.radius_mm / sc_ - 0.5 <= c <= sc.cols - 0.5 - tube.radius_mm / sc_)
            ri, ci = int(np.clip(round(r), 0, sc.rows - 1)), int(np.clip(round(c), 0, sc.cols - 1))
            win = diff[k, max(ri - 12, 0): ri + 13, max(ci - 12, 0): ci + 13]
            cnr = float(win.max()) / sigma if win.size else 0.0
            if in_view:
                assert rec["cnr"] == pytest.approx(cnr, rel=0.03, abs=0.05), (name, k)
            if in_view and abs(cnr - sc.visible_min_cnr) < 0.1:
                continue  # too close to the threshold to call
            if in_view and abs(rec["fill"] - sc.visible_min_fill) < 0.01:
                continue
            expect = bool(in_view and rec["fill"] >= sc.visible_min_fill and cnr >= sc.visible_min_cnr)
            assert rec["visible"] == expect, (name, k, rec)
            assert (name in row["visible"]) == expect
            n_checked += 1
            n_visible += expect
    # the case must exercise every reason: beyond the ends, outside the image, air, visible
    assert {"ok", "cut", "beyond_tube_end", "outside_image"} <= statuses
    assert 0.3 * n_checked < n_visible < 0.95 * n_checked


def test_clinical_falloff_anatomy_and_vessels():
    sc = _clinical(snr=None, psf_fwhm_mm=0.0, coil_shading=0.0, end_air=None, slab_offset_mm=0.0,
                   rows=256, cols=256, n_slices=5)
    ph = P.render(sc, 2)
    v = ph.volume.voxels.astype(np.float64)
    _, rc = ph.crossings()
    k_last = ph.volume.n_slices - 1
    # falloff: a voxel deep inside parallel tube P1 goes from 1 to falloff_far over the slab
    for k in range(ph.volume.n_slices):
        r, c = np.round(rc[k, 0]).astype(int)
        assert v[k, r, c] == pytest.approx(SIGNAL * sc.falloff_far ** (k / k_last), rel=1e-5)
    # the frame sits in air between the thighs: without the tubes, nothing at the crossings
    empty = P.render(sc.replace(missing_tubes=ph.frame.tube_names), 2).volume.voxels
    assert all(empty[k, int(round(r)), int(round(c))] == 0.0
               for k in range(ph.volume.n_slices) for r, c in rc[k] if np.isfinite(r))
    # the thighs: fat rim at fat_signal (8 mm deep inside the outline of the +x thigh,
    # along the line through its centre), muscle darker inside
    an = sc.anatomy
    thigh = max(ph.truth["anatomy"]["thighs"], key=lambda t: t["centre_lps"][0])
    cx, cy, _ = thigh["centre_lps"]
    a, _ = thigh["semi_axes_mm"]
    for k in (0, k_last):
        f = sc.falloff_far ** (k / k_last) * SIGNAL
        rim = ph.volume.lps_to_pixel(k, [cx - a + an.fat_mm / 2, cy, 0.0])
        r, c = np.round(rim).astype(int)
        if 0 <= c < sc.cols:
            assert empty[k, r, c] == pytest.approx(an.fat_signal * f, rel=1e-4)
        centre_gap = ph.volume.lps_to_pixel(k, [cx - a - 3.0, cy, 0.0])  # 3 mm outside
        r, c = np.round(centre_gap).astype(int)
        assert empty[k, r, c] == 0.0
    # vessels: full voxels on their axis hold their signal (in the slab's middle slice)
    assert len(ph.truth["anatomy"]["vessels"]) == an.vessels
    for ves in ph.truth["anatomy"]["vessels"]:
        if ves["radius_mm"] < 2.0:
            continue
        q, d = np.array(ves["point_lps"]), np.array(ves["direction_lps"])
        k = ph.volume.n_slices // 2
        o, n = ph.volume.origins_lps[k], ph.volume.normal
        p = q + (o - q) @ n / (d @ n) * d
        r, c = np.round(ph.volume.lps_to_pixel(k, p)).astype(int)
        f = sc.falloff_far ** (k / k_last) * SIGNAL
        assert empty[k, r, c] == pytest.approx(ves["signal"] * f, rel=1e-3)


def test_clinical_same_seed_same_image_and_anatomy_leaves_the_pose_alone():
    a, b = P.render(_clinical(n_slices=3), 9), P.render(_clinical(n_slices=3), 9)
    assert a.volume.voxels.tobytes() == b.volume.voxels.tobytes()
    assert a.truth == b.truth
    bare = P.render(_clinical(n_slices=3, anatomy=None, end_air=None), 9)
    assert bare.truth["frame_to_lps"] == a.truth["frame_to_lps"]
    assert bare.truth["coil_shading_direction_lps"] == a.truth["coil_shading_direction_lps"]
    other = P.render(_clinical(n_slices=3), 10)
    assert other.truth["anatomy"] != a.truth["anatomy"]


def test_anatomy_and_end_air_errors_name_the_key():
    with pytest.raises(InputError, match="anatomy has unknown key 'fat'"):
        P.load_scenario("clinical", anatomy={"fat": 1})
    with pytest.raises(InputError, match="end_air.end"):
        P.load_scenario("clinical", end_air={"end": "left"})
    with pytest.raises(InputError, match="fat_mm in"):
        P.load_scenario("clinical", anatomy={"fat_mm": 100})
    with pytest.raises(InputError, match="tube_signal names unknown tube 'Q1'"):
        P.render(P.load_scenario("paper", tube_signal={"Q1": 0.5}), 0)
    with pytest.raises(InputError, match="overlaps"):
        P.render(P.load_scenario("paper", bubbles=[{"tube": "P1", "at_mm": 1.0, "radius_mm": 2.0}],
                                 end_air={"end": "bottom", "length_mm": [4, 4]}), 0)


# ----------------------------------------------------------------------------- as built, gradients


def _line_plane(a, d, o, n):
    t = (o - a) @ n / (d @ n)
    return a + t * d


def test_as_built_tubes_and_crossings_match_a_direct_construction():
    # Explicit deviations, built here by hand: faces 0.6 mm closer in x and 0.4 mm
    # wider in y (a scale about the frame centre), P1 tilted 0.5 deg about frame y and
    # moved 0.3 mm along x, P4 moved 0.25 mm along z (its diagonal line moves).
    dev = {"P1": {"tilt_deg": [0.0, 0.5, 0.0], "offset_mm": [0.3, 0.0, 0.0]},
           "P4": {"offset_mm": [0.0, 0.0, 0.25]}}
    sc = clean(frame_to_lps=pose_matrix((4.0, -3.0, 10.0), (0.4, -0.3, 0.2)),
               as_built={"face_spacing_mm": [-0.6, 0.4, 0.0], "tubes": dev})
    ph = P.render(sc, 1)
    nominal = P.render(sc.replace(as_built=None), 1)
    pose = np.array(ph.truth["frame_to_lps"])
    assert ph.truth["frame_to_lps"] == nominal.truth["frame_to_lps"]  # same pose
    scale = np.array([1 - 0.6 / 60, 1 + 0.4 / 60, 1.0])
    _, rc = ph.crossings()
    _, rc_nom = nominal.crossings()
    checked = []
    for i, tube in enumerate(ph.frame.tubes):
        a, b = np.asarray(tube.start) * scale, np.asarray(tube.end) * scale  # centre (0,0,0)
        mid = (a + b) / 2
        if tube.name in dev:
            rot = Rotation.from_rotvec(np.radians(dev[tube.name].get("tilt_deg", [0, 0, 0])))
            off = np.array(dev[tube.name].get("offset_mm", [0, 0, 0]))
            a, b = mid + rot.apply(a - mid) + off, mid + rot.apply(b - mid) + off
        rec = ph.truth["as_built"]["tubes"][i]
        assert np.allclose(rec["start_mm"], a, atol=1e-9) and np.allclose(rec["end_mm"], b, atol=1e-9)
        a_l, b_l = (pose @ np.append(a, 1))[:3], (pose @ np.append(b, 1))[:3]
        assert np.allclose(ph.truth["tubes"][i]["start_lps"], a_l, atol=1e-9)
        d = (b_l - a_l) / np.linalg.norm(b_l - a_l)
        for k in range(ph.volume.n_slices):
            p = _line_plane(a_l, d, ph.volume.origins_lps[k], ph.volume.normal)
            assert np.allclose(ph.truth["crossings"][k]["tubes"][i]["lps"], p, atol=1e-9)
            # and the image shows them there, not at the nominal crossings
            got = tube_measures(ph, k, i, SIGNAL)
            if got is not None and tube.is_parallel:
                assert np.abs(got[0] - rc[k, i]).max() < 0.01
                checked.append(np.abs(rc[k, i] - rc_nom[k, i]).max())
    assert len(checked) == 4 * ph.volume.n_slices
    assert min(checked) > 0.3  # px: every parallel tube is off its nominal place by more
    assert ph.truth["as_built"]["rigid_fit"]["rms_mm"] > 0.1
    assert ph.built_frame is not ph.frame and ph.frame.name == "z001"


def test_random_as_built_frame_is_one_physical_frame_within_tolerance():
    ab = {"random_offset_mm": 0.4, "random_tilt_deg": 0.3, "random_face_spacing_mm": 0.5, "seed": 11}
    sc = clean(rows=64, cols=64, n_slices=1, as_built=ab)
    a, b = P.render(sc, 1), P.render(sc, 2)  # two scans (poses) of the same frame
    assert a.truth["as_built"] == b.truth["as_built"]
    assert a.truth["frame_to_lps"] != b.truth["frame_to_lps"]
    other = P.render(sc.replace(as_built={**ab, "seed": 12}), 1)
    assert other.truth["as_built"] != a.truth["as_built"]
    spacing = np.array(a.truth["as_built"]["face_spacing_mm"])
    assert np.all(np.abs(spacing) <= 0.5) and np.abs(spacing).max() > 0.05
    for rec, tube in zip(a.truth["as_built"]["tubes"], a.frame.tubes):
        # the face scaling moves a tube by at most half the spacing error per axis
        assert np.all(np.abs(rec["mid_offset_mm"]) <= 0.4 + 0.25 + 1e-9)
        assert rec["angle_deg"] <= math.sqrt(3) * 0.3 + 0.5  # tilt (+ shear of diagonals)
    # without a seed of its own the frame follows the render seed
    c, d = (P.render(sc.replace(as_built={**ab, "seed": None}), s) for s in (1, 2))
    assert c.truth["as_built"] != d.truth["as_built"]


def _warp_by_hand(x, iso, s, g, R):
    """The documented displacement, written out independently of the library."""
    u = np.asarray(x, float) - iso
    q = u[0] ** 2 + u[1] ** 2
    return np.array([
        s[0] * u[0] + g[0] * u[0] * (q - 4 * u[2] ** 2) / R**3,
        s[1] * u[1] + g[1] * u[1] * (q - 4 * u[2] ** 2) / R**3,
        s[2] * u[2] + g[2] * u[2] * (2 * u[2] ** 2 - 3 * q) / (2 * R**3),
    ])


GRAD = {"gradient_scale": [0.004, -0.003, 0.005], "gradient_nonlinearity_mm": [4.0, -3.0, 6.0],
        "gradient_radius_mm": 150.0, "gradient_isocentre_lps": [-10.0, 5.0, -20.0]}


@pytest.mark.parametrize("orientation", ["axial", "coronal"])
def test_gradient_warp_moves_a_known_point_by_the_documented_amount(orientation):
    # A capsule-free sphere fixed in LPS, 80 mm from the isocentre: its image is the
    # same sphere moved by D(p); the intensity centroid in the slice through it gives
    # the in-plane components (axial: x, y; coronal: x, z).
    p = np.array([50.0, -45.0, 25.0])
    iso = np.array(GRAD["gradient_isocentre_lps"])
    expect = p + _warp_by_hand(p, iso, GRAD["gradient_scale"], GRAD["gradient_nonlinearity_mm"], 150.0)
    assert np.linalg.norm(expect - p) > 0.3  # a real move (0.36 mm)
    base = dict(frame_to_lps=pose_matrix(), orientation=orientation, n_slices=1, rows=160, cols=160,
                fov_centre_lps=p.tolist(), missing_tubes=["P1", "P2", "P3", "P4", "P5", "P6", "P7"],
                distractors=[{"centre_mm": p.tolist(), "radius_mm": 4.0, "space": "lps"}])
    normal = {"axial": 2, "coronal": 1}[orientation]
    base["slab_offset_mm"] = float(expect[normal])  # axial normal +z, coronal +y
    ph = P.render(clean(**base, **GRAD), 0)
    vol = ph.volume
    img = vol.voxels[0].astype(np.float64)
    rr, cc = np.indices(img.shape)
    rc = np.array([(img * rr).sum(), (img * cc).sum()]) / img.sum()
    seen = vol.pixel_to_lps(0, *rc)
    in_plane = [ax for ax in range(3) if ax != normal]
    assert np.abs(seen[in_plane] - expect[in_plane]).max() < 2e-3, (seen - expect)
    assert ph.truth["distractors"][0]["centre_lps"] == pytest.approx(p.tolist())


def test_gradient_warp_truth_crossings_are_where_the_tubes_land():
    # Tubes under a warp: each truth crossing solves n . W(a + t d) = plane (checked
    # here by bisection on the hand-written field), its physical source point lies on
    # the tube, and the rendered blobs' centroids sit on the crossings.
    sc = clean(frame_to_lps=pose_matrix((3.0, 2.0, 7.0), (0.2, 0.1, 0.3)), **GRAD)
    ph = P.render(sc, 0)
    plain = P.render(sc.replace(gradient_scale=[0, 0, 0], gradient_nonlinearity_mm=[0, 0, 0]), 0)
    iso = np.array(GRAD["gradient_isocentre_lps"])
    warp = lambda x: x + _warp_by_hand(x, iso, GRAD["gradient_scale"], GRAD["gradient_nonlinearity_mm"], 150.0)  # noqa: E731
    n = ph.volume.normal
    _, rc = ph.crossings()
    for i, tube in enumerate(ph.truth["tubes"]):
        a, e = np.array(tube["start_lps"]), np.array(tube["end_lps"])
        d = (e - a) / np.linalg.norm(e - a)
        for k, row in enumerate(ph.truth["crossings"]):
            s_k = ph.volume.origins_lps[k] @ n
            lo, hi = -20.0, 80.0
            for _ in range(80):
                mid = (lo + hi) / 2
                lo, hi = (mid, hi) if (warp(a + mid * d) @ n - s_k) * (d @ n) < 0 else (lo, mid)
            rec = row["tubes"][i]
            assert rec["axial_mm"] == pytest.approx(lo, abs=1e-6)
            assert np.allclose(rec["lps"], warp(a + lo * d), atol=1e-6)
            assert np.allclose(rec["source_lps"], a + lo * d, atol=1e-6)
            got = tube_measures(ph, k, i, SIGNAL)
            if got is not None:
                assert np.abs(got[0] - rc[k, i]).max() < (0.01 if ph.frame.tubes[i].is_parallel else 0.02)
    moved = np.linalg.norm(ph.crossings()[0] - plain.crossings()[0], axis=-1)
    assert moved.max() > 0.2  # mm: the warp is visible at the frame
    g = ph.truth["gradient"]
    assert g["isocentre_lps"] == GRAD["gradient_isocentre_lps"] and "R^3" in g["model"]


def test_gradient_isocentre_defaults_to_the_volume_centre():
    sc = clean(n_slices=4, gradient_nonlinearity_mm=[5.0, 5.0, 5.0])
    ph = P.render(sc, 2)
    vol = ph.volume
    centre = np.mean([vol.pixel_to_lps(k, (sc.rows - 1) / 2, (sc.cols - 1) / 2) for k in range(4)], axis=0)
    assert np.allclose(ph.truth["gradient"]["isocentre_lps"], centre, atol=1e-9)
    with pytest.raises(InputError, match="as_built has unknown key 'offset'"):
        P.load_scenario("paper", as_built={"offset": 1})
    with pytest.raises(InputError, match="unknown tube 'Q1'"):
        P.render(P.load_scenario("paper", as_built={"tubes": {"Q1": {"offset_mm": [0, 0, 1]}}}), 0)
    with pytest.raises(InputError, match="gradient_scale"):
        P.load_scenario("paper", gradient_scale=[0.5, 0, 0])


# ----------------------------------------------------------------------------- nine-tube frames


def _frame_json(name):
    path = Path(__file__).resolve().parents[1] / "phantoms" / "frames" / f"{name}.json"
    return json.loads(path.read_text())


@pytest.mark.parametrize("frame", ["z002", "z003"])
def test_nine_tube_frames_render_where_their_model_says(frame):
    # Three separate Z's (no shared corners; z003's parallel tubes run from z = +35
    # down to z = -35): every tube crosses every slice where the model's line does,
    # and each blob stands alone with its centroid on that crossing.
    ph = P.render(clean(f"{frame}-paper", n_slices=3), 6)
    model = _frame_json(frame)
    pose = np.array(ph.truth["frame_to_lps"])
    _, rc = ph.crossings()
    assert len(model["tubes"]) == 9
    for i, t in enumerate(model["tubes"]):
        a = (pose @ np.append(t["start"], 1.0))[:3]
        b = (pose @ np.append(t["end"], 1.0))[:3]
        d = (b - a) / np.linalg.norm(b - a)
        for k in range(ph.volume.n_slices):
            rec = ph.truth["crossings"][k]["tubes"][i]
            assert rec["tube"] == t["name"] and rec["visible"]
            assert np.allclose(rec["lps"], _line_plane(a, d, ph.volume.origins_lps[k], ph.volume.normal), atol=1e-9)
            got = tube_measures(ph, k, i, SIGNAL)
            assert got is not None  # no neighbour touches it
            tol = 0.01 if t["kind"] == "parallel" else 0.02
            assert np.abs(got[0] - rc[k, i]).max() < tol, (t["name"], k)
            assert got[1] * 0.25 * 3.0 == pytest.approx(expected_volume_mm3(ph.truth, ph.frame.tubes[i], 3.0), rel=0.01)


def test_fluid_z_range_follows_frame_z_whichever_way_a_tube_runs():
    lo, hi = -9.0, 23.0
    sc = clean("z003-paper", n_slices=1, rows=64, cols=64, fluid_z_mm=[lo, hi])
    ph = P.render(sc, 0)
    for t, rec in zip(_frame_json("z003")["tubes"], ph.truth["tubes"]):
        a, b = np.array(t["start"], float), np.array(t["end"], float)
        length = np.linalg.norm(b - a)
        dz = (b[2] - a[2]) / length  # z003: -1 for T1, T3, ... (start above end)
        ta, tb = sorted(((lo - a[2]) / dz, (hi - a[2]) / dz))
        assert rec["fluid_range_mm"] == pytest.approx([max(ta, 0.0), min(tb, length)], abs=1e-9)
    # in the image (frame axes = LPS axes): a slab above the fluid holds none, one
    # through its middle a full crossing of all 9 tubes
    pose = pose_matrix((0, 0, 0), (0.1, 40.2, 0.3))  # frame centre (0, -40, 0) near LPS 0
    # (the caps are perpendicular to the axis: a diagonal's fluid reaches R sin 45 deg
    # = 2.1 mm above hi; the slab above starts 3 mm above it)
    for z, n_full in ((hi + 3.0 + 1.5, 0), (hi - 1.5 - 0.01, 9), (0.5 * (lo + hi), 9)):
        img = P.render(clean("z003-paper", n_slices=1, fluid_z_mm=[lo, hi], frame_to_lps=pose,
                             slab_offset_mm=z - 0.3), 0)  # slab centre at frame z
        recs = img.truth["crossings"][0]["tubes"]
        fills = [t["fill"] for t in recs]
        if z < 0.5 * (lo + hi) + 1:
            assert all(f == pytest.approx(1.0, abs=1e-3) for f in fills)
            assert all(t["complete"] and t["visible"] for t in recs)
        elif n_full:  # slab just below hi: the parallel tubes' flat caps are just above it
            for i, (rec, tube) in enumerate(zip(recs, img.frame.tubes)):
                if tube.is_parallel:
                    assert rec["fill"] == pytest.approx(1.0, abs=1e-3) and rec["complete"]
                    centroid, _ = tube_measures(img, 0, i, SIGNAL)
                    assert np.abs(centroid - rec["pixel_rc"]).max() < 0.01
                else:  # a diagonal's cap cuts its section: seen, but off the crossing
                    assert 0.5 < rec["fill"] < 0.99 and rec["visible"] and not rec["complete"]
                    centroid, _ = tube_measures(img, 0, i, SIGNAL)
                    assert np.abs(centroid - rec["pixel_rc"]).max() > 0.5
        else:
            assert img.volume.voxels.max() == 0.0
    with pytest.raises(InputError, match="T1 holds no fluid"):
        P.render(clean("z003-paper", fluid_z_mm=[40.0, 50.0]), 0)
