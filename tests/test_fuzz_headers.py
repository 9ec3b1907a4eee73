"""Property: whatever happens to the DICOM headers of a good series, ``zframe localize``
ends with exit 0, 1 or 2 and a message, never a traceback, and never through the CLI's
catch-all ("unexpected ..."), which would mean an input problem without a clear message.

Mutations (on one to three files of a good phantom series): delete a tag, or set it to
a random string, number, list of numbers or integer, writing the element with whatever
VR the garbage needs (explicit VR files keep it, as a broken exporter would).

Bounded: 25 examples, well under a minute. ``ZFRAME_FUZZ_EXAMPLES=500`` runs more.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pydicom
import pytest
from hypothesis import HealthCheck, given, reject, settings
from hypothesis import strategies as st
from pydicom.dataelem import DataElement

from zframe import io, phantom
from zframe.cli import main

TAGS = [
    "ImagePositionPatient", "ImageOrientationPatient", "PixelSpacing", "Rows", "Columns",
    "SliceThickness", "SpacingBetweenSlices", "RescaleSlope", "RescaleIntercept", "BitsAllocated",
    "BitsStored", "HighBit", "PixelRepresentation", "SamplesPerPixel", "PhotometricInterpretation",
    "SeriesInstanceUID", "SOPClassUID", "SeriesDescription", "NumberOfFrames", "PlanarConfiguration",
    "PixelData", "TransferSyntaxUID",
]
_META = {"TransferSyntaxUID"}

_text = st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=24)
_num = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=32),
    st.integers(-(2**31), 2**31),
    st.sampled_from([0, -1, 1, 1e-30, 1e30]),
)
_value = st.one_of(
    st.tuples(st.just("delete")),
    st.tuples(st.just("text"), _text),
    st.tuples(st.just("number"), _num),
    st.tuples(st.just("numbers"), st.lists(_num, min_size=0, max_size=7)),
    st.tuples(st.just("uint"), st.integers(0, 65535)),
    st.tuples(st.just("uid"), st.sampled_from(["1.2.840.10008.1.2", "1.2.840.10008.1.2.2", "1.2.3",
                                               "1.2.840.10008.1.2.4.50", "1.2.840.10008.5.1.4.1.1.7"])),
)
_mutation = st.tuples(st.sampled_from(TAGS), _value)


@pytest.fixture(scope="module")
def good_series(tmp_path_factory):
    ph = phantom.render("paper", 2)
    d = tmp_path_factory.mktemp("fuzz") / "good"
    io.write_dicom_series(ph.volume, d, uid_seed=2)
    return d


def _as_text(v) -> str:
    return io.format_ds(v) if isinstance(v, float) and abs(v) < 1e15 and v == v and abs(v) != float("inf") else str(v)


def _mutate(path: Path, tag: str, value) -> None:
    ds = pydicom.dcmread(path)
    target = ds.file_meta if tag in _META else ds
    kind = value[0]
    if kind == "delete":
        if tag in target:
            del target[tag]
    else:
        keyword_tag = pydicom.datadict.tag_for_keyword(tag)
        if kind == "text":
            elem = DataElement(keyword_tag, "LO", value[1])
        elif kind == "number":
            elem = DataElement(keyword_tag, "LO", _as_text(value[1]))
        elif kind == "numbers":
            elem = DataElement(keyword_tag, "LO", "\\".join(_as_text(v) for v in value[1]))
        elif kind == "uint":
            elem = DataElement(keyword_tag, "US", value[1])
        else:
            elem = DataElement(keyword_tag, "UI", value[1])
        if tag == "PixelData" and kind != "uint":
            elem = DataElement(keyword_tag, "OB", value[1].encode() if isinstance(value[1], str) else b"\x01\x02")
        target[keyword_tag] = elem
    with pydicom.config.disable_value_validation():
        pydicom.dcmwrite(path, ds, enforce_file_format=False)


@settings(
    max_examples=int(os.environ.get("ZFRAME_FUZZ_EXAMPLES", "25")),
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(
    mutations=st.lists(_mutation, min_size=1, max_size=3),
    which=st.lists(st.integers(0, 6), min_size=1, max_size=3, unique=True),
)
def test_mutated_headers_end_in_a_clear_exit(good_series, capsys, mutations, which):
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp) / "scan"
        shutil.copytree(good_series, d)
        files = sorted(d.glob("IM*.dcm"))
        for i in which:
            for tag, value in mutations:
                try:
                    _mutate(files[i], tag, value)
                except (ValueError, TypeError, OverflowError, KeyError, AttributeError):
                    # pydicom could not write this garbage at all: not an input zframe can see
                    reject()
        capsys.readouterr()
        rc = main(["localize", str(d)])
        out, err = capsys.readouterr()
    assert rc in (0, 1, 2), (rc, mutations, which)
    assert (out + err).strip(), "no message at all"
    assert "Traceback" not in out + err
    assert "unexpected" not in err, f"catch-all reached for {mutations} on files {which}: {err}"
    if rc == 2:
        assert "zframe: error: " in err
