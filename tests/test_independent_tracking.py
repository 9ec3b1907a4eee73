"""Issue 22's "Must show" on moving-frame sequences drawn by a renderer that is not
zframe's (``tests/independent_renderer.py``), written as DICOM by its own writer and
replayed with the CLI: ``zframe track DIR --replay --out track.jsonl``.

- an update per image (``index`` 0..n-1, in acquisition order);
- each step (0.5 mm, 0.5 deg, or both) noticed within 2 images: an update at the first
  or second image after it says ``moving``;
- no settled pose off the truth *at its image* by more than 0.3 mm (the largest
  displacement of any tube end point);
- at the end of each still phase the pose is settled and within 0.05 mm (the frame
  origin) and 0.1 deg of the truth.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import independent_renderer as ir

REPO = Path(__file__).resolve().parents[1]


def _track(dicom_dir, out, *extra):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    r = subprocess.run([sys.executable, "-m", "zframe.cli", "track", str(dicom_dir), "--replay", "--out", str(out),
                        *extra], capture_output=True, text=True, timeout=600, env=env)
    lines = [json.loads(x) for x in out.read_text().splitlines()] if out.exists() else []
    return r, lines


def _endpoint_error_mm(a, b, tubes) -> float:
    pts = np.vstack(tubes[:2])
    pts = np.c_[pts, np.ones(len(pts))]
    return float(np.linalg.norm((pts @ np.asarray(a).T - pts @ np.asarray(b).T)[:, :3], axis=1).max())


def _pose_error(a, b) -> tuple[float, float]:
    a, b = np.asarray(a), np.asarray(b)
    r = a[:3, :3].T @ b[:3, :3]
    ang = float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))))
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3])), ang


def _sequence(frame, seed, phases, order, n_slices=7, shape=(256, 256)):
    rng = np.random.default_rng(seed)
    start = ir.random_pose(rng)
    tubes = ir.frame_tubes(frame)
    ends = np.vstack(tubes[:2])
    centre = start[:3, :3] @ ((ends.max(0) + ends.min(0)) / 2) + start[:3, 3]
    slices = ir.slab(centre, (0, 0, 1), (1, 0, 0), n_slices, shape=shape)
    images, steps = ir.moving_sequence(frame, start, phases, slices, rng, order=order)
    return images, steps, tubes


SEQUENCES = {
    # a 0.5 mm step along L, then a 0.5 deg tilt about A-P, the slab scanned in order
    "z001-sequential": ("z001", 3, [("still", 14), ("step", [0.5, 0, 0], [0, 0, 0]), ("still", 14),
                                    ("step", [0, 0, 0], [0, 0.5, 0]), ("still", 14)], "sequential"),
    # both at once (0.5 mm along an oblique line, 0.5 deg about another), interleaved order
    "z001-interleaved": ("z001", 5, [("still", 10), ("step", [0.3, -0.3, 0.283], [0.3, 0.0, 0.4]),
                                     ("still", 14)], "interleaved"),
    # the nine-tube z003 frame (416 x 416 slices; slow): a step of both kinds
    "z003-sequential": ("z003", 7, [("still", 14), ("step", [0.0, 0.5, 0.0], [0.0, 0.0, 0.5]), ("still", 14)],
                        "sequential"),
}
SLOW = {"z003-sequential"}


@pytest.fixture(scope="module", params=[pytest.param(k, marks=[pytest.mark.slow] if k in SLOW else [])
                                        for k in sorted(SEQUENCES)])
def replayed(request, tmp_path_factory):
    frame, seed, phases, order = SEQUENCES[request.param]
    images, steps, tubes = _sequence(frame, seed, phases, order, shape=(416, 416) if frame == "z003" else (256, 256))
    d = tmp_path_factory.mktemp(request.param)
    ir.write_series(images, d / "dicom", seed=seed)
    r, lines = _track(d / "dicom", d / "track.jsonl", "--frame", frame)
    return images, steps, tubes, r, lines


def test_an_update_per_image(replayed):
    images, _, _, r, lines = replayed
    assert r.returncode == 0, r.stderr[-2000:]
    assert "Traceback" not in r.stderr
    assert [x["index"] for x in lines] == list(range(len(images)))
    times = [x["time_s"] for x in lines]
    assert times == sorted(times) and times[1] == pytest.approx(1.0)


def test_each_step_is_noticed_within_two_images(replayed):
    _, steps, _, _, lines = replayed
    for s in steps:
        states = [lines[i]["state"] for i in (s, s + 1)]
        assert "moving" in states, (s, [(x["index"], x["state"], x["reason"]) for x in lines[s - 1:s + 3]])


def test_no_settled_pose_is_off_the_truth_at_its_image(replayed):
    images, _, tubes, _, lines = replayed
    worst = 0.0
    for x in lines:
        if x["state"] != "settled":
            continue
        assert x["frame_to_lps"] is not None
        err = _endpoint_error_mm(x["frame_to_lps"], images[x["index"]][2], tubes)
        assert err <= 0.3, (x["index"], err, x["reason"])
        worst = max(worst, err)
    assert sum(x["state"] == "settled" for x in lines) >= len(lines) // 2


def test_the_end_of_each_still_phase_is_settled_and_close(replayed):
    images, steps, _, _, lines = replayed
    for end in [s - 1 for s in steps] + [len(images) - 1]:
        x = lines[end]
        assert x["state"] == "settled", (end, x["state"], x["reason"])
        dt, ang = _pose_error(x["frame_to_lps"], images[end][2])
        assert dt <= 0.05 and ang <= 0.1, (end, dt, ang)


def test_a_step_noticed_in_an_image_too_thin_for_a_pose_is_reported_moving():
    from zframe.tracking import SliceGeometry, Tracker

    rng = np.random.default_rng(1003)
    start = ir.random_pose(rng)
    slices = ir.slab(start[:3, 3], (0.25, 0.1, 1.0), (1, 0, 0), 7)  # oblique: 15 deg off the frame's z
    images, steps = ir.moving_sequence("z001", start, [("still", 14), ("step", [0, 0, 0.5], [0, 0, 0]),
                                                       ("still", 2)], slices, rng)
    tracker = Tracker("z001")
    ups = [tracker.update(p, SliceGeometry(sl.origin, sl.row_dir, sl.col_dir, sl.spacing, sl.thickness_mm), float(i))
           for i, (p, sl, _) in enumerate(images)]
    s = steps[0]
    assert ups[s - 1].state == "settled"
    assert "moved" in ups[s].reason  # the tracker did notice it ...
    assert any(u.state == "moving" or u.moved_at is not None for u in ups[s:s + 2])  # ... and must say so


def _oblique_z003_slab(rng):
    """A random z003 pose, its tubes, and a 7-slice slab 15 deg oblique through the
    middle of its first two tubes (416 x 416 pixels)."""
    start = ir.random_pose(rng)
    tubes = ir.frame_tubes("z003")
    ends = np.vstack(tubes[:2])
    centre = start[:3, :3] @ ((ends.max(0) + ends.min(0)) / 2) + start[:3, 3]
    return start, tubes, ir.slab(centre, (0.25, 0.1, 1.0), (1, 0, 0), 7, shape=(416, 416))


def test_a_still_z003_frame_in_an_oblique_slab_is_never_called_moving():
    from zframe.tracking import SliceGeometry, Tracker

    rng = np.random.default_rng(216616087)
    start, tubes, slices = _oblique_z003_slab(rng)
    images, _ = ir.moving_sequence("z003", start, [("still", 8)], slices, rng)
    tracker = Tracker("z003")
    states = [tracker.update(p, SliceGeometry(sl.origin, sl.row_dir, sl.col_dir, sl.spacing, sl.thickness_mm),
                             float(i)).state for i, (p, sl, _) in enumerate(images)]
    assert states[1:] == ["settled"] * 7, states


@pytest.fixture(scope="module")
def oblique_z003_tilt():
    """A z003 frame in a 15-deg oblique slab: 14 still images, a 0.5 deg tilt about P,
    one image after it."""
    rng = np.random.default_rng(1675291434)
    start, tubes, slices = _oblique_z003_slab(rng)
    images, _ = ir.moving_sequence("z003", start, [("still", 14), ("step", [0, 0, 0], [0, 0.5, 0]), ("still", 1)],
                                   slices, rng)
    return images, tubes


def _track_images(frame, images):
    from zframe.tracking import SliceGeometry, Tracker

    tracker = Tracker(frame)
    return [tracker.update(p, SliceGeometry(sl.origin, sl.row_dir, sl.col_dir, sl.spacing, sl.thickness_mm),
                           float(i)) for i, (p, sl, _) in enumerate(images)]


def test_no_numerical_warning_resets_the_track(oblique_z003_tilt):
    images, _ = oblique_z003_tilt
    ups = _track_images("z003", images)
    assert not [u.index for u in ups if "unexpected" in u.reason]


def test_a_settled_pose_never_rests_on_the_old_images_alone_after_a_tilt(oblique_z003_tilt):
    import warnings

    images, tubes = oblique_z003_tilt
    with warnings.catch_warnings():  # as the CLI runs (see test_no_numerical_warning_resets_the_track)
        warnings.simplefilter("ignore", RuntimeWarning)
        ups = _track_images("z003", images)
    for up in ups:
        if up.state == "settled":
            err = _endpoint_error_mm(up.frame_to_lps.matrix, images[up.index][2], tubes)
            assert err <= 0.3, (up.index, err, up.n_centres, up.reason)


def test_after_the_tilt_the_step_is_noticed_within_two_images_and_settles_at_the_truth():
    """The same tilt with three still images after it: the image after the step is in
    doubt (no pose vouched for at it), the next one notices the move (``moving``, its
    pose from the images after the move), and the track settles at the new pose."""
    import warnings

    rng = np.random.default_rng(1675291434)
    start, tubes, slices = _oblique_z003_slab(rng)
    images, steps = ir.moving_sequence("z003", start, [("still", 14), ("step", [0, 0, 0], [0, 0.5, 0]),
                                                       ("still", 3)], slices, rng)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ups = _track_images("z003", images)
    s = steps[0]
    assert ups[s - 1].state == "settled"
    assert "moving" in [ups[i].state for i in (s, s + 1)], [(u.index, u.state, u.reason) for u in ups[s:s + 2]]
    for up in ups:
        if up.state in ("settled", "moving") and up.frame_to_lps is not None and up.index >= s:
            assert _endpoint_error_mm(up.frame_to_lps.matrix, images[up.index][2], tubes) <= 0.3, up.index
    assert ups[-1].state == "settled"
    dt, ang = _pose_error(ups[-1].frame_to_lps.matrix, images[-1][2])
    assert dt <= 0.05 and ang <= 0.1, (dt, ang)
