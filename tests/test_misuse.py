"""Library misuse (issue 9, section 5): every public call of ``zframe.transform``,
``zframe.volume`` and ``zframe.io`` answers a wrong argument with ``TypeError`` (wrong
kind of thing) or ``ValueError`` (right kind, bad value) naming the argument, never an
AttributeError from deep inside, and never a silently altered value (a complex matrix
losing its imaginary part, ``tol=nan`` accepting anything)."""

from __future__ import annotations

import decimal
import os

import numpy as np
import pytest

from zframe import io
from zframe.transform import (
    MAX_MATRIX_TOL,
    RigidTransform,
    itk_tfm_text,
    read_itk_tfm,
    rotation_error_deg,
    write_itk_tfm,
)
from zframe.volume import DIRECTION_TOLERANCE, MAX_SPACING_MM, MIN_SPACING_MM, Volume, spacing_problem

I = RigidTransform.identity()
T = RigidTransform.from_rotvec_deg([0, 0, 30], [1, 2, 3])

MISUSES = {
    # name: (call, exception, words in the message)
    "from_matrix-complex": (lambda: RigidTransform.from_matrix(np.eye(4) + 0j), TypeError, "matrix must hold real"),
    "from_matrix-complex-part": (lambda: RigidTransform.from_matrix(np.eye(4) + 1e-3j), TypeError, "complex"),
    "from_matrix-text": (lambda: RigidTransform.from_matrix([["1", "0", "0", "0"]] * 4), TypeError, "matrix"),
    "from_matrix-None": (lambda: RigidTransform.from_matrix(None), TypeError, "matrix"),
    "from_matrix-bool": (lambda: RigidTransform.from_matrix(np.eye(4, dtype=bool)), TypeError, "matrix"),
    "from_matrix-ragged": (lambda: RigidTransform.from_matrix([[1, 0], [0]]), TypeError, "matrix"),
    "from_matrix-decimal": (lambda: RigidTransform.from_matrix(np.array(
        [[decimal.Decimal(int(i == j)) for j in range(4)] for i in range(4)], object)), TypeError, "Decimal"),
    "from_matrix-a-transform": (lambda: RigidTransform.from_matrix(T), TypeError, ".matrix"),
    "from_matrix-tol-nan": (lambda: RigidTransform.from_matrix(np.eye(4), tol=float("nan")), ValueError, "tol"),
    "from_matrix-tol-negative": (lambda: RigidTransform.from_matrix(np.eye(4), tol=-1e-4), ValueError, "tol"),
    "from_matrix-tol-inf": (lambda: RigidTransform.from_matrix(np.eye(4), tol=float("inf")), ValueError, "tol"),
    "from_matrix-tol-huge": (lambda: RigidTransform.from_matrix(np.eye(4), tol=1.0), ValueError,
                             f"at most {MAX_MATRIX_TOL:g}"),
    "from_matrix-tol-text": (lambda: RigidTransform.from_matrix(np.eye(4), tol="1e-4"), TypeError, "tol"),
    "constructor-complex-translation": (lambda: RigidTransform(np.eye(3), [1j, 0, 0]), TypeError, "translation"),
    "constructor-text-rotation": (lambda: RigidTransform("eye", [0, 0, 0]), TypeError, "rotation"),
    "quaternion-complex": (lambda: RigidTransform.from_quaternion([0, 0, 0, 1j]), TypeError, "quaternion"),
    "quaternion-flag-text": (lambda: RigidTransform.from_quaternion([0, 0, 0, 1], scalar_first="yes"), TypeError,
                             "scalar_first"),
    "rotvec-None": (lambda: RigidTransform.from_rotvec(None), TypeError, "rotation vector"),
    "rotvec-deg-complex": (lambda: RigidTransform.from_rotvec_deg([1j, 0, 0]), TypeError, "rotation vector"),
    "euler-intrinsic-text": (lambda: RigidTransform.from_euler_deg("xyz", [0, 0, 0], intrinsic="no"), TypeError,
                             "intrinsic"),
    "euler-angles-text": (lambda: RigidTransform.from_euler_deg("xyz", "abc", intrinsic=True), TypeError,
                          "angles_deg"),
    "as_euler-intrinsic-None": (lambda: T.as_euler_deg("xyz", intrinsic=None), TypeError, "intrinsic"),
    "rotation_error-None-first": (lambda: rotation_error_deg(None, T), TypeError, "a must be a RigidTransform"),
    "rotation_error-matrix-second": (lambda: rotation_error_deg(T, np.eye(4)), TypeError,
                                     "b must be a RigidTransform"),
    "is_close-None": (lambda: T.is_close(None), TypeError, "other must be a RigidTransform"),
    "is_close-tol-nan": (lambda: T.is_close(T, tol_mm=float("nan")), ValueError, "tol_mm"),
    "is_identity-tol-negative": (lambda: I.is_identity(tol_deg=-1), ValueError, "tol_deg"),
    "apply-scalar": (lambda: T.apply(3.0), ValueError, "3 coordinates"),
    "apply-complex": (lambda: T.apply([1j, 0, 0]), TypeError, "points"),
    "apply-text": (lambda: T.apply("abc"), TypeError, "points"),
    "apply_vector-2d": (lambda: T.apply_vector([1.0, 2.0]), ValueError, "3 coordinates"),
    "compose-with-matrix": (lambda: T @ np.eye(4), TypeError, "from_matrix"),
    "compose-matrix-with": (lambda: np.eye(4) @ T, TypeError, "RigidTransform"),
    "itk_tfm_text-None": (lambda: itk_tfm_text(None), TypeError, "RigidTransform"),
    "write_itk_tfm-path-None": (lambda: write_itk_tfm(None, T), TypeError, "path"),
    "read_itk_tfm-path-None": (lambda: read_itk_tfm(None), TypeError, "path"),
    "read_itk_tfm-tol-nan": (lambda: read_itk_tfm("x.tfm", tol=float("nan")), ValueError, "tol"),
    "load-None": (lambda: io.load(None), TypeError, "path must be a file or folder path"),
    "load-number": (lambda: io.load(3), TypeError, "path"),
    "load-series-number": (lambda: io.load(".", series=1), TypeError, "series"),
    "list_series-None": (lambda: io.list_series(None), TypeError, "path"),
    "write_output-content-None": (lambda: io.write_output("x.txt", None), TypeError, "content"),
    "input_paths-None": (lambda: io.input_paths(None), TypeError, "path"),
}


@pytest.mark.parametrize("case", list(MISUSES), ids=list(MISUSES))
def test_misuse_raises_a_named_type_or_value_error(case):
    call, exc, words = MISUSES[case]
    with pytest.raises(exc) as info:
        call()
    assert words in str(info.value)
    assert not isinstance(info.value, AttributeError)


def test_from_matrix_tol_is_honoured_and_the_result_is_a_rotation():
    """A tolerance is a real bound: within it the rotation is re-orthonormalized, beyond
    it the matrix is refused."""
    m = np.eye(4)
    m[0, 1] = 0.004  # |R^T R - I| = 0.004
    with pytest.raises(ValueError, match="not orthonormal"):
        RigidTransform.from_matrix(m)
    t = RigidTransform.from_matrix(m, tol=0.01)
    assert np.abs(t.rotation.T @ t.rotation - np.eye(3)).max() < 1e-12
    assert t.rotation_angle_deg < 0.2  # the nearest rotation, not something else


def test_real_valued_inputs_of_every_numeric_kind_still_work():
    m = T.matrix
    for variant in (m.tolist(), m.astype(np.float32), np.array(m, object)):
        assert RigidTransform.from_matrix(variant, tol=1e-6).is_close(T, 1e-5, 1e-4)
    assert RigidTransform.from_matrix(np.eye(4, dtype=int)).is_identity()
    assert np.allclose(T.apply(np.array([[1, 2, 3]], np.int16)), T.apply([[1.0, 2.0, 3.0]]))


# ----------------------------------------------------------------- Volume
def _volume(**change):
    kw = dict(voxels=np.zeros((2, 4, 5), np.float32), origins_lps=[[0, 0, 0], [0, 0, 3]], row_dir=[1, 0, 0],
              col_dir=[0, 1, 0], pixel_spacing_mm=(0.5, 0.5), slice_thickness_mm=3.0)
    kw.update(change)
    return Volume(**kw)


@pytest.mark.parametrize("change, exc, words", [
    (dict(voxels=[[[1.0]]]), TypeError, "voxels must be a numpy array"),
    (dict(voxels=np.zeros((2, 4, 5), complex)), TypeError, "real numbers"),
    (dict(voxels=np.zeros((2, 4, 5), bool)), TypeError, "real numbers"),
    (dict(voxels=np.zeros((2, 0, 5), np.float32)), ValueError, "none empty"),
    (dict(voxels=np.zeros((4, 5), np.float32)), ValueError, "must be 3D"),
    (dict(origins_lps=[[0, 0, 0]]), ValueError, "one LPS point per slice"),
    (dict(origins_lps=[[0, 0, 0], [0, 0, np.nan]]), ValueError, "origins_lps must be finite"),
    (dict(origins_lps=[[0, 0, 0], [0, 0, 1j]]), TypeError, "origins_lps"),
    (dict(row_dir=[1.01, 0, 0]), ValueError, "row direction has length 1.01"),
    (dict(col_dir=[np.sin(np.radians(0.3)), np.cos(np.radians(0.3)), 0]), ValueError, "89.700 degrees apart"),
    (dict(row_dir="x"), TypeError, "row_dir"),
    (dict(pixel_spacing_mm=(2e-5, 0.5)), ValueError, "pixel_spacing_mm[0] (row): 2e-05 mm is outside"),
    (dict(pixel_spacing_mm=(0.5, float("nan"))), ValueError, "pixel_spacing_mm[1] (column): nan is not a finite"),
    (dict(pixel_spacing_mm=0.5), ValueError, "(row, column) spacing"),
    (dict(slice_thickness_mm=0.0), ValueError, "slice_thickness_mm: 0 mm is outside"),
    (dict(slice_thickness_mm=None), TypeError, "slice_thickness_mm must be a real number"),
    (dict(slice_thickness_mm=True), TypeError, "slice_thickness_mm"),
    (dict(source=5), TypeError, "source must be a str"),
    (dict(meta=[]), TypeError, "meta must be a dict"),
    (dict(warnings=[1]), TypeError, "warnings must be strings"),
], ids=lambda v: v if isinstance(v, str) else None)
def test_volume_refuses_bad_geometry_with_a_named_error(change, exc, words):
    with pytest.raises(exc) as info:
        _volume(**change)
    assert words in str(info.value)


def test_volume_accepts_the_tolerance_edges():
    off = DIRECTION_TOLERANCE * 0.9  # within the shared tolerance: accepted, normalized
    v = _volume(row_dir=[1 + off, 0, 0], col_dir=[off, 1, 0], pixel_spacing_mm=(MIN_SPACING_MM, MAX_SPACING_MM),
                warnings=None)
    assert abs(np.linalg.norm(v.row_dir) - 1) < 1e-12 and v.warnings == ()
    assert spacing_problem(MIN_SPACING_MM) is None and spacing_problem(MAX_SPACING_MM) is None
    assert spacing_problem(MIN_SPACING_MM * 0.99) and spacing_problem(MAX_SPACING_MM * 1.01)


def test_printable_and_bytes_paths(tmp_path):
    raw = os.fsdecode(b"caf\xe9")
    assert io.printable(raw) == "caf\\xe9" and io.printable("café") == "café"
    assert io.printable("\ud800x") == "\\ud800x"  # a surrogate that is not from a file name
    with pytest.raises(io.InputError, match="no such file or folder"):
        io.load(bytes(tmp_path) + b"/missing-\xff")
