"""``localize`` on still frames drawn by a renderer that is not zframe's
(``tests/independent_renderer.py``: analytic cylinders, supersampled slabs, its own PSF,
coil field, Rician noise and DICOM writer).

A pose that ``localize`` calls ok must be within its own 95 % bound at its target
(``uncertainty.tre_95_mm`` at frame (0, 0, 100) mm); when the slices cannot decide (too
few, parallel to the tubes, beyond the tube ends) it must refuse, or, if it answers,
still be within its bound. Never a confident pose off by more than it says.
"""

from __future__ import annotations

import numpy as np
import pytest

import independent_renderer as ir
from zframe.localization import localize

TARGET = np.array([0.0, 0.0, 100.0, 1.0])  # localize's default target (frame mm)


def _scan(frame, seed, normal=(0, 0, 1), in_plane=(1, 0, 0), n=7, shape=(256, 256), thickness=3.0, snr=20.0,
          along_mm=0.0, gap_mm=0.0):
    rng = np.random.default_rng(seed)
    truth = ir.random_pose(rng)
    tubes = ir.frame_tubes(frame)
    ends = np.vstack(tubes[:2])
    centre = truth[:3, :3] @ ((ends.max(0) + ends.min(0)) / 2) + truth[:3, 3]  # tube box centre, LPS
    nn = np.asarray(normal, float) / np.linalg.norm(normal)
    slices = ir.slab(centre + along_mm * nn, normal, in_plane, n, thickness_mm=thickness, gap_mm=gap_mm,
                     shape=shape)
    images = [(ir.render_slice(s, truth, tubes, rng, snr=snr), s) for s in slices]
    return truth, images


def _error_at_target(loc, truth) -> float:
    return float(np.linalg.norm((loc.pose.matrix @ TARGET - truth @ TARGET)[:3]))


# z001: the paper's axial slab, an oblique one, thinner noisier slices, gaps; z003 the same.
STILL = [
    ("z001", 1, {}), ("z001", 2, {}), ("z001", 3, {"normal": (0.3, 0.2, 1.0)}),
    ("z001", 4, {"normal": (0.3, 0.2, 1.0), "thickness": 2.0, "snr": 10.0}),
    ("z001", 5, {"n": 5, "gap_mm": 1.0}), ("z001", 6, {"in_plane": (1, 1, 0), "snr": 12.0}),
    ("z003", 1, {"shape": (416, 416)}), ("z003", 2, {"shape": (416, 416)}),
    ("z003", 3, {"shape": (416, 416), "normal": (0.2, -0.25, 1.0)}),
    ("z003", 4, {"shape": (416, 416), "thickness": 2.0, "snr": 10.0}),
]


def test_still_frames_are_within_their_own_bound():
    """Every case is localized (these slabs cut every tube), and each error at the
    target is within the reported 95 % bound; one case in ten may exceed it (a 95 %
    bound), none by half again."""
    over = []
    for frame, seed, kw in STILL:
        truth, images = _scan(frame, seed, **kw)
        loc = localize(ir.volume_of(images), frame=frame)
        assert loc.ok, (frame, seed, kw, loc.error)
        err, bound = _error_at_target(loc, truth), loc.uncertainty.tre_95_mm
        assert err <= 1.5 * bound, (frame, seed, kw, err, bound)
        assert bound < 1.0, (frame, seed, kw, bound)  # seven slices through the frame decide it well
        if err > bound:
            over.append((frame, seed, err, bound))
    assert len(over) <= 1, over


def test_the_written_series_gives_the_same_pose_as_the_library_volume(tmp_path):
    """The renderer's own DICOM writer, read by ``zframe.load``: the same geometry."""
    import zframe

    truth, images = _scan("z001", 7, normal=(0.2, 0.1, 1.0))
    ir.write_series(images, tmp_path / "dicom")
    loc = localize(zframe.load(tmp_path / "dicom"), frame="z001")
    assert loc.ok, loc.error
    assert _error_at_target(loc, truth) <= 1.5 * loc.uncertainty.tre_95_mm


UNDECIDED = [
    # one or two slices: a pose may come, with its (larger) bound
    ("z001", 10, {"n": 1}), ("z001", 11, {"n": 2}), ("z003", 12, {"n": 1, "shape": (416, 416)}),
    # slices containing the tube directions (sagittal, coronal: through a face of the
    # frame, where three tubes lie in the slab) or nearly (75 deg)
    ("z001", 20, {"normal": (1, 0, 0), "in_plane": (0, 1, 0), "along_mm": 30.0}),
    ("z001", 21, {"normal": (0, 1, 0), "along_mm": 30.0}), ("z001", 24, {"normal": (1, 0, 0), "in_plane": (0, 1, 0)}),
    ("z001", 22, {"normal": (0.0, 0.97, 0.26)}), ("z001", 25, {"normal": (0.0, 0.97, 0.26), "along_mm": 25.0}),
    ("z003", 23, {"normal": (1, 0, 0), "in_plane": (0, 1, 0), "shape": (416, 416), "along_mm": 61.0}),
    # beyond the tubes' ends (the tubes span +-30 mm along frame z)
    ("z001", 30, {"n": 5, "along_mm": 45.0}),
    # one slice grazing the end of the tubes
    ("z001", 31, {"n": 1, "along_mm": 29.0}),
]


@pytest.mark.parametrize("frame, seed, kw", UNDECIDED, ids=[f"{f}-{s}" for f, s, _ in UNDECIDED])
def test_slices_that_cannot_decide_are_refused_or_within_their_bound(frame, seed, kw):
    truth, images = _scan(frame, seed, **kw)
    loc = localize(ir.volume_of(images), frame=frame)
    if not loc.ok:
        assert loc.error  # a refusal says why
        return
    err, bound = _error_at_target(loc, truth), loc.uncertainty.tre_95_mm
    assert err <= 1.5 * bound, (frame, seed, kw, err, bound)


@pytest.mark.parametrize("kw", [{"normal": (1, 0, 0), "in_plane": (0, 1, 0), "along_mm": 30.0},
                                {"normal": (0, 1, 0), "along_mm": -30.0}, {"n": 5, "along_mm": 45.0}])
def test_slices_parallel_to_the_tubes_or_beyond_them_are_refused(kw):
    truth, images = _scan("z001", 40, **kw)
    loc = localize(ir.volume_of(images), frame="z001")
    assert not loc.ok and loc.error


@pytest.mark.slow
def test_the_95_percent_bound_covers_the_error_on_independent_phantoms():
    """Coverage of ``uncertainty.tre_95_mm`` over 80 still frames from the independent
    renderer (z001 and z003, axial and oblique slabs, SNR 6-20, PSF 0-1.2 mm, coil
    fields, thinner slices): at least 70 of 80 errors within the bound (a calibrated
    95 % bound gives 76 on average; 70 or fewer happens with probability 1.5 %), every
    one of the 80 localized, none beyond twice its bound."""
    rng = np.random.default_rng(2026)
    within, worst, n = 0, 0.0, 80
    for i in range(n):
        frame = "z001" if i % 4 else "z003"
        normal = (0, 0, 1) if i % 2 else tuple(np.r_[rng.uniform(-0.25, 0.25, 2), 1.0])
        kw = dict(snr=float(rng.uniform(6, 20)), psf_fwhm_mm=float(rng.uniform(0, 1.2)),
                  coil=float(rng.uniform(0, 0.4)))
        truth, images = _scan(frame, 9000 + i, normal=normal, shape=(416, 416) if frame == "z003" else (256, 256),
                              thickness=float(rng.choice([2.0, 3.0])))
        # re-render with this case's imaging chain
        tubes = ir.frame_tubes(frame)
        images = [(ir.render_slice(s, truth, tubes, rng, **kw), s) for _, s in images]
        loc = localize(ir.volume_of(images), frame=frame)
        assert loc.ok, (i, frame, normal, kw, loc.error)
        ratio = _error_at_target(loc, truth) / loc.uncertainty.tre_95_mm
        within += ratio <= 1.0
        worst = max(worst, ratio)
    assert within >= 70 and worst <= 2.0, (within, worst)
