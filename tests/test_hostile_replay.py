"""``zframe track SERIES --replay`` against hostile recorded series (issue 22's "Bad
input"): a clear log line or error for each (file, tag, what to do), never a
traceback, and never an output written over what the user has when the input is
refused. The series are drawn by the independent renderer (``tests/independent_renderer.py``).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import independent_renderer as ir
from zframe.errors import InputError
from zframe.tracking.replay import acquisition_order, replay_images

REPO = Path(__file__).resolve().parents[1]
N_SLICES = 5


def _cli(*args):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    r = subprocess.run([sys.executable, "-m", "zframe.cli", *map(str, args)], capture_output=True, text=True,
                       timeout=600, env=env)
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    return r


def _lines(path):
    return [json.loads(x) for x in Path(path).read_text().splitlines()]


@pytest.fixture(scope="module")
def still(tmp_path_factory):
    """A still z001 frame, a 5-slice axial slab scanned twice (10 images), as DICOM."""
    rng = np.random.default_rng(31)
    truth = ir.random_pose(rng)
    slices = ir.slab(truth[:3, 3], (0, 0, 1), (1, 0, 0), N_SLICES, shape=(192, 192))
    images, _ = ir.moving_sequence("z001", truth, [("still", 2 * N_SLICES)], slices, rng)
    d = tmp_path_factory.mktemp("still")
    ir.write_series(images, d / "dicom", seed=31)
    return d / "dicom", images, truth


def _variant(still, tmp_path, edit) -> Path:
    import pydicom

    src, _, _ = still
    out = tmp_path / "series"
    shutil.copytree(src, out)
    for i, f in enumerate(sorted(out.glob("*.dcm"))):
        ds = pydicom.dcmread(f)
        if edit(i, ds) is not False:
            ds.save_as(f)
    return out


def test_mixed_frames_of_reference_are_refused_and_no_output_is_touched(still, tmp_path):
    """Before: replayed as one track across two coordinate systems, silently."""
    def edit(i, ds):
        if i >= N_SLICES:
            ds.FrameOfReferenceUID = "1.2.826.0.1.3680043.2.1125.99"

    series = _variant(still, tmp_path, edit)
    with pytest.raises(InputError, match="2 frames of reference"):
        replay_images(series)
    mine = tmp_path / "mine.jsonl"
    mine.write_text("the user's own track\n")
    r = _cli("track", series, "--replay", "--out", mine, "--force")
    assert r.returncode == 2 and "FrameOfReferenceUID (0020,0052)" in r.stderr
    assert mine.read_text() == "the user's own track\n"  # refused before any output was opened
    r = _cli("track", series, "--replay", "--out", tmp_path / "new.jsonl")
    assert r.returncode == 2 and not (tmp_path / "new.jsonl").exists()


def test_some_images_without_a_frame_of_reference_are_replayed_with_a_warning(still, tmp_path):
    def edit(i, ds):
        if i == 3:
            del ds.FrameOfReferenceUID

    warnings = []
    images = list(replay_images(_variant(still, tmp_path, edit), warnings=warnings))
    assert len(images) == 2 * N_SLICES and any("no FrameOfReferenceUID" in w for w in warnings)


def test_a_series_running_past_midnight_without_dates_keeps_its_order(still, tmp_path):
    """Before: the images after midnight (small times of day) were replayed first."""
    def edit(i, ds):
        del ds.AcquisitionDate, ds.ContentDate
        t = (23 * 3600 + 59 * 60 + 57 + i) % 86400
        ds.AcquisitionTime = ds.ContentTime = f"{t // 3600:02d}{t // 60 % 60:02d}{t % 60:02d}"
        ds.InstanceNumber = 50 - i  # so that the order can only come from the times

    images = list(replay_images(_variant(still, tmp_path, edit)))
    assert [Path(im.source).name for im in images] == [f"img_{i:04d}.dcm" for i in range(2 * N_SLICES)]
    assert [im.time_s for im in images] == pytest.approx(list(range(2 * N_SLICES)))


def test_dates_on_some_images_only_fall_back_to_times_of_day():
    import pydicom

    headers = []
    for i in range(4):
        ds = pydicom.Dataset()
        ds.AcquisitionTime = f"1000{i:02d}"
        if i % 2:
            ds.AcquisitionDate = "20250101"
        ds.InstanceNumber = 9 - i
        headers.append(ds)
    order, times, rule = acquisition_order(headers)
    assert order == [0, 1, 2, 3] and times == pytest.approx([0, 1, 2, 3]) and rule == "AcquisitionTime"


def test_images_with_broken_geometry_are_skipped_with_their_tag_named(still, tmp_path):
    def edit(i, ds):
        if i == 2:
            ds.ImageOrientationPatient = ["1", "0.2", "0", "0", "1", "0"]  # not unit length
        if i == 4:
            del ds.ImagePositionPatient
        if i == 6:
            ds.PixelSpacing = ["0", "0.5"]

    series = _variant(still, tmp_path, edit)
    r = _cli("track", series, "--replay", "--out", tmp_path / "t.jsonl")
    assert r.returncode == 0, r.stderr[-2000:]
    for text in ("img_0002.dcm: ImageOrientationPatient (0020,0037)", "img_0004.dcm: required tag "
                 "ImagePositionPatient", "img_0006.dcm: PixelSpacing (0028,0030)"):
        assert text in r.stderr, text
    assert len(_lines(tmp_path / "t.jsonl")) == 2 * N_SLICES - 3


def test_outputs_never_replace_an_input_nor_each_other(still, tmp_path):
    src, _, _ = still
    first = sorted(src.glob("*.dcm"))[0]
    before = first.read_bytes()
    for args in (["--out", first, "--force"], ["--out", src / "t.jsonl"], ["--report", src / "t.html", "--force"],
                 ["--out", tmp_path / "same.html", "--report", tmp_path / "same.html"]):
        r = _cli("track", src, "--replay", *args)
        assert r.returncode == 2, (args, r.stderr)
    assert first.read_bytes() == before and not (src / "t.jsonl").exists() and not (src / "t.html").exists()
    assert not (tmp_path / "same.html").exists()


def test_mixed_orientations_and_pixel_grids_in_one_series_never_give_a_wrong_settled_pose(tmp_path):
    """Axial and 10-degree-tilted slabs (and a coarser grid) alternating in one series,
    the frame still: each grid change restarts the window, every settled pose is true."""
    rng = np.random.default_rng(41)
    truth = ir.random_pose(rng)
    tubes = ir.frame_tubes("z001")
    grids = [ir.slab(truth[:3, 3], (0, 0, 1), (1, 0, 0), N_SLICES, shape=(192, 192)),
             ir.slab(truth[:3, 3], (0.17, 0, 1), (1, 0, 0), N_SLICES, shape=(192, 192)),
             ir.slab(truth[:3, 3], (0, 0, 1), (1, 0, 0), N_SLICES, shape=(160, 160), spacing=(0.6, 0.6))]
    images = []
    for i in range(15):
        sl = grids[(i // 3) % 3][i % N_SLICES]
        images.append((ir.render_slice(sl, truth, tubes, rng), sl))
    ir.write_series(images, tmp_path / "dicom", seed=41)
    r = _cli("track", tmp_path / "dicom", "--replay", "--out", tmp_path / "t.jsonl")
    assert r.returncode == 0, r.stderr[-2000:]
    lines = _lines(tmp_path / "t.jsonl")
    assert [x["index"] for x in lines] == list(range(15))
    for x in lines:
        if x["state"] == "settled":
            d = np.linalg.norm(np.asarray(x["frame_to_lps"])[:3, 3] - truth[:3, 3])
            assert d < 0.3, (x["index"], d)
    assert lines[-1]["state"] == "settled"


# ---------------------------------------------------------------------- NIfTI time series


@pytest.fixture(scope="module")
def nifti(still, tmp_path_factory):
    """The still series as a 4D NIfTI (x, y, z, t: 2 volumes of 5 slices), written with
    nibabel here; ``make(name, **header)`` writes a variant."""
    import nibabel as nib

    _, images, _ = still
    data = np.stack([np.stack([images[t * N_SLICES + k][0].T for k in range(N_SLICES)], axis=-1)
                     for t in range(2)], axis=-1).astype(np.float32)
    s0, s1 = images[0][1], images[1][1]
    aff = np.eye(4)
    aff[:3, 0] = s0.row_dir * s0.spacing[1]
    aff[:3, 1] = s0.col_dir * s0.spacing[0]
    aff[:3, 2] = s1.origin - s0.origin
    aff[:3, 3] = s0.origin
    ras = np.diag([-1.0, -1.0, 1.0, 1.0]) @ aff
    d = tmp_path_factory.mktemp("nifti")

    def make(name, code=1, duration=1.0, tr=5.0, dim_info=True, qform=None, pixels=None):
        img = nib.Nifti1Image(data if pixels is None else pixels, ras)
        img.set_qform(ras if qform is None else qform, 1)
        img.set_sform(ras, 1)
        h = img.header
        h.set_xyzt_units("mm", "sec")
        h["pixdim"][4] = tr
        if dim_info:
            h.set_dim_info(slice=2)
        h["slice_code"], h["slice_duration"] = code, duration
        h["slice_start"], h["slice_end"] = 0, N_SLICES - 1
        path = d / name
        nib.save(img, path)
        return path

    return make, data, ras


@pytest.mark.parametrize("header, warning", [
    ({"code": 9}, "slice_code 9 is none of"),
    ({"code": 255}, "slice_code 255 is none of"),
    ({"code": 3, "dim_info": False}, "dim_info names no slice dimension"),
    ({"duration": float("nan")}, "slice_duration nan"),
    ({"duration": 4.0}, "slice_duration 4.0"),        # 5 x 4 s do not fit in a TR of 5 s
    ({"duration": -1.0}, "slice_duration -1.0"),
])
def test_a_bad_slice_timing_header_is_named_and_every_image_replayed(nifti, header, warning):
    """Before: an unknown slice_code was taken as sequential without a word, and a NaN,
    negative or too long slice_duration made the slice times go backwards or NaN, so
    the tracker refused every image (or most) as out of order."""
    make, _, _ = nifti
    path = make(f"bad{abs(hash(str(header)))}.nii.gz", **header)
    warnings = []
    images = list(replay_images(path, warnings=warnings))
    assert any(warning in w for w in warnings), warnings
    assert len(images) == 2 * N_SLICES
    times = [im.time_s for im in images]
    assert all(np.isfinite(times)) and times == sorted(times)


def test_a_nifti_with_contradictory_qform_and_sform_needs_a_choice(nifti, tmp_path):
    """Before: refused with advice to pass --nifti-transform, which ``zframe track`` did
    not accept."""
    make, _, ras = nifti
    q = ras.copy()
    q[:3, 3] += [2.0, 0.0, 0.0]
    path = make("contra.nii.gz", qform=q)
    r = _cli("track", path, "--replay", "--out", tmp_path / "a.jsonl")
    assert r.returncode == 2 and "--nifti-transform" in r.stderr and not (tmp_path / "a.jsonl").exists()
    r = _cli("track", path, "--replay", "--out", tmp_path / "b.jsonl", "--nifti-transform", "sform")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "the sform is used" in r.stderr
    r2 = _cli("track", path, "--replay", "--out", tmp_path / "c.jsonl", "--nifti-transform", "qform")
    sform = np.asarray(_lines(tmp_path / "b.jsonl")[-1]["frame_to_lps"])
    qform = np.asarray(_lines(tmp_path / "c.jsonl")[-1]["frame_to_lps"])
    assert r2.returncode == 0 and np.linalg.norm(sform[:3, 3] - qform[:3, 3]) == pytest.approx(2.0, abs=0.05)


def test_nan_pixels_in_a_nifti_series_are_tracked(nifti, tmp_path, still):
    make, data, _ = nifti
    _, _, truth = still
    bad = data.copy()
    bad[:6, :6, 2, 0] = np.nan
    bad[-6:, -6:, 3, 1] = np.inf
    path = make("nan.nii.gz", pixels=bad)
    r = _cli("track", path, "--replay", "--out", tmp_path / "t.jsonl")
    assert r.returncode == 0, r.stderr[-2000:]
    lines = _lines(tmp_path / "t.jsonl")
    assert len(lines) == 2 * N_SLICES and lines[-1]["state"] == "settled"
    assert np.linalg.norm(np.asarray(lines[-1]["frame_to_lps"])[:3, 3] - truth[:3, 3]) < 0.1


def test_a_nifti_input_is_never_written_over(nifti, tmp_path):
    make, _, _ = nifti
    path = make("input.nii.gz")
    before = path.read_bytes()
    r = _cli("track", path, "--replay", "--out", path, "--force")
    assert r.returncode == 2 and "never writes over an input" in r.stderr and path.read_bytes() == before


def test_a_time_series_longer_than_the_voxel_limit_is_replayed_volume_by_volume(nifti, monkeypatch):
    """The limit bounds one volume (one is in memory at a time), not the series: before,
    a series of more voxels in all than ``ZFRAME_MAX_VOXELS`` was refused whole."""
    make, data, _ = nifti
    path = make("long.nii.gz")
    per_volume = int(np.prod(data.shape[:3]))
    monkeypatch.setenv("ZFRAME_MAX_VOXELS", str(int(per_volume * 1.5)))
    assert len(list(replay_images(path))) == 2 * N_SLICES
    monkeypatch.setenv("ZFRAME_MAX_VOXELS", str(per_volume - 1))
    with pytest.raises(InputError, match="per volume"):
        replay_images(path)


def test_a_truncated_nifti_series_is_refused_before_the_first_image(nifti, tmp_path):
    import nibabel as nib

    make, data, _ = nifti
    gz = make("full.nii.gz")
    raw_path = tmp_path / "full.nii"
    nib.save(nib.load(gz), raw_path)
    cut = tmp_path / "cut.nii"
    cut.write_bytes(raw_path.read_bytes()[: raw_path.stat().st_size - 1000])
    with pytest.raises(InputError, match="cut.nii: the header claims .* truncated"):
        replay_images(cut)
    out = tmp_path / "t.jsonl"
    r = _cli("track", cut, "--replay", "--out", out)
    assert r.returncode == 2 and not out.exists()


def test_an_instance_stored_twice_is_replayed_once(still, tmp_path):
    """Before: a file copied into the folder (or a subfolder) was two images at one
    position, and counted twice toward 'images agree'."""
    src, _, _ = still
    series = tmp_path / "dup"
    shutil.copytree(src, series)
    shutil.copy(series / "img_0003.dcm", series / "copy_of_3.dcm")
    (series / "sub").mkdir()
    shutil.copy(series / "img_0004.dcm", series / "sub" / "img_0004.dcm")
    warnings = []
    images = list(replay_images(series, warnings=warnings))
    assert len(images) == 2 * N_SLICES
    assert sum("the same SOPInstanceUID (0008,0018)" in w for w in warnings) == 2


def test_a_series_none_of_whose_images_can_be_read_writes_nothing(still, tmp_path):
    """Before: --out was created (or, with --force, emptied) before the first image was
    read, so a series whose every image is refused left an empty track behind."""
    def edit(i, ds):
        del ds.ImagePositionPatient

    series = _variant(still, tmp_path, edit)
    mine = tmp_path / "mine.jsonl"
    mine.write_text("the user's own track\n")
    r = _cli("track", series, "--replay", "--out", mine, "--force")
    assert r.returncode == 2 and "no image could be replayed" in r.stderr and "ImagePositionPatient" in r.stderr
    assert mine.read_text() == "the user's own track\n"
    one = sorted(series.glob("*.dcm"))[0]
    r = _cli("track", one, "--replay", "--out", tmp_path / "new.jsonl")
    assert r.returncode == 2 and "ImagePositionPatient" in r.stderr and not (tmp_path / "new.jsonl").exists()


def test_a_bad_direction_hint_is_refused_at_once(still):
    """Before: ``--z-toward Q`` was accepted and every image then ended 'lost' with an
    'unexpected ValueError in the tracker' (exit 1)."""
    from zframe.tracking import Tracker

    src, _, _ = still
    for flag in ("--z-toward", "--x-toward"):
        r = _cli("track", src, "--replay", flag, "Q")
        assert r.returncode == 2 and "invalid choice: 'Q'" in r.stderr
    with pytest.raises(ValueError, match="z_toward must be one of"):
        Tracker("z001", z_toward="Q")
    with pytest.raises(ValueError, match="x_toward"):
        Tracker("z001", x_toward=[0, 0, 0])
