"""The HTML QA report: self-contained, complete, and drawing the right things in the right place."""

from __future__ import annotations

import base64
import io as _io
import re
from pathlib import Path

import numpy as np
import pytest

from zframe import io, phantom
from zframe.localization import localize
from zframe.qa import _slice_marks, crop_box, html_report

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"

_URI = re.compile(r"data:image/png;base64,([A-Za-z0-9+/=]+)")


@pytest.fixture(scope="module")
def paper():
    ph = phantom.render("paper", 4)
    return ph, localize(ph.volume)


def _pngs(text: str) -> list[np.ndarray]:
    import matplotlib.image as mpimg

    out = []
    for b64 in _URI.findall(text):
        raw = base64.b64decode(b64)
        assert raw[:8] == b"\x89PNG\r\n\x1a\n"
        out.append(mpimg.imread(_io.BytesIO(raw), format="png"))
    return out


def test_report_is_self_contained_and_complete(paper):
    ph, loc = paper
    assert loc.ok
    text = html_report(ph.volume, loc, source="phantom <paper> & co")
    assert text.startswith("<!DOCTYPE html>") and text.rstrip().endswith("</html>")
    # nothing fetched from elsewhere
    assert not re.search(r"""(src|href)\s*=\s*['"](?!data:)""", text)
    assert "<script" not in text and "could not draw" not in text
    # the source is escaped, never injected
    assert "phantom &lt;paper&gt; &amp; co" in text and "<paper>" not in text
    assert "OK &mdash;" in text and "FAILED" not in text
    # pose in LPS and RAS, with the translation as printed
    assert "frame -&gt; LPS" in text and "frame -&gt; RAS" in text
    t = loc.pose.translation
    assert f"{t[0]:11.6f}".strip() in text and f"{-t[0]:11.6f}".strip() in text
    assert f"{loc.residual_rms_mm:.3f}" in text
    # one image per slice used plus the 3D view, each a real picture
    images = _pngs(text)
    assert len(images) == len(loc.slices_used) + 1
    for img in images:
        assert img.shape[0] > 200 and img.shape[1] > 200 and img.std() > 0.05
    # the residual table has one row per fiducial
    table = text.split("<h2>Fiducials</h2>")[1]
    assert table.count("<tr") == len(loc.fiducials) + 1


def test_markers_where_the_tubes_are(paper):
    ph, loc = paper
    r0, c0, r1, c1 = crop_box(ph.volume, loc)
    for k in loc.slices_used:
        marks = _slice_marks(ph.volume, loc, None, k)
        fids = {f.tube: f for f in loc.fiducials if f.slice == k}
        assert {name for name, _, _ in marks.detected} == set(fids)
        for name, rc, _ in marks.detected:
            assert np.allclose(rc, fids[name].centre_rc)
            assert r0 <= rc[0] < r1 and c0 <= rc[1] < c1  # inside the crop
            # the predicted centre is drawn next to the detected one (good fit: < 2 px)
            assert np.linalg.norm(marks.predicted[name] - rc) < 2.0
    # the crop is much smaller than the image but holds the whole posed frame
    assert (r1 - r0) < ph.volume.shape[1] and (c1 - c0) < ph.volume.shape[2]


def test_distractor_marked_as_unused_candidate():
    sc = phantom.load_scenario("paper", distractors=[{"centre_mm": [45, 0, 0], "radius_mm": 3.0, "space": "lps"}])
    ph = phantom.render(sc, 0)
    loc = localize(ph.volume)
    assert loc.ok
    k = loc.slices_used[len(loc.slices_used) // 2]
    marks = _slice_marks(ph.volume, loc, None, k)
    want = ph.volume.lps_to_pixel(k, np.array([45.0, 0.0, 0.0]))
    dist = [np.linalg.norm(rc - want) for rc, _ in marks.unused]
    assert dist and min(dist) < 3.0, "the distractor sphere is not marked as an unused candidate"
    text = html_report(ph.volume, loc)
    assert "not used: " in text and "not assigned to a tube" in text


def test_failed_localization_report():
    ph = phantom.render("paper", 0)
    loc = localize(ph.volume, max_rms_mm=0.001)  # a pose, refused by its quality check
    assert not loc.ok and loc.pose is not None
    text = html_report(ph.volume, loc)
    assert "FAILED &mdash;" in text and "quality check" in text and "must not be used" in text
    assert "could not draw" not in text and len(_pngs(text)) >= 2


def test_no_candidates_at_all_report():
    ph = phantom.render(phantom.load_scenario("paper", rows=100, cols=100), 0)
    loc = localize(ph.volume)
    assert not loc.ok and loc.pose is None
    text = html_report(ph.volume, loc)
    assert "FAILED" in text and "No pose was found" in text and "No slice showed any candidate" in text
    assert "could not draw" not in text


def test_single_slice_report_with_warning():
    ph = phantom.render(phantom.load_scenario("paper", n_slices=1), 0)
    loc = localize(ph.volume)
    text = html_report(ph.volume, loc)
    assert loc.ok and "only one slice" in text and "single slice" in text
    assert len(_pngs(text)) == 2 and "could not draw" not in text


@pytest.mark.skipif(not (REAL / "CoverTemplateMasked.nrrd").exists(), reason=f"real scans not found in {REAL}")
def test_real_scan_report():
    vol = io.load(REAL / "CoverTemplateMasked.nrrd")
    loc = localize(vol)
    text = html_report(vol, loc, source="CoverTemplateMasked.nrrd")
    assert loc.ok and "OK &mdash;" in text
    assert len(_pngs(text)) == 8  # slices 5-11 and the 3D view
    assert text.count("no candidate blob") == 13  # the empty slices are listed with their reason
