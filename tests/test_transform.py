"""RigidTransform against hand-written formulas (Rodrigues, elementary rotations,
numpy matrix algebra) and against SimpleITK for the ITK transform files."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from zframe.errors import InputError
from zframe.transform import (
    LPS_TO_RAS,
    RigidTransform,
    itk_tfm_text,
    read_itk_tfm,
    rotation_error_deg,
    write_itk_tfm,
)

D3 = np.diag([-1.0, -1.0, 1.0])


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


_ELEMENTARY = {"x": _rx, "y": _ry, "z": _rz}


def _rodrigues(axis, angle):
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def _quat_xyzw_to_matrix(q):
    x, y, z, w = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _random_transform(rng, max_t=100.0):
    axis = rng.normal(size=3)
    angle = rng.uniform(0.1, np.pi - 0.1)
    return _rodrigues(axis, angle), rng.uniform(-max_t, max_t, 3)


# ------------------------------------------------------------------ validation
@pytest.mark.parametrize(
    "matrix, words",
    [
        (np.eye(3), "4x4"),
        (np.full((4, 4), np.nan), "NaN"),
        (np.vstack([np.eye(4)[:3], [0, 0, 1, 1]]), "bottom row"),
        (np.diag([2.0, 1.0, 1.0, 1.0]), "not orthonormal"),
        (np.diag([-1.0, 1.0, 1.0, 1.0]), "reflection"),
    ],
)
def test_from_matrix_names_the_defect(matrix, words):
    with pytest.raises(ValueError, match=words):
        RigidTransform.from_matrix(matrix)


def test_from_matrix_accepts_tiny_float_noise_and_reorthonormalizes():
    rng = np.random.default_rng(0)
    r, t = _random_transform(rng)
    m = np.eye(4)
    m[:3, :3] = r + 1e-7 * rng.normal(size=(3, 3))
    m[:3, 3] = t
    out = RigidTransform.from_matrix(m)
    assert np.abs(out.rotation.T @ out.rotation - np.eye(3)).max() < 1e-12
    assert np.linalg.det(out.rotation) == pytest.approx(1.0, abs=1e-12)


# ------------------------------------------------------------------ parameterizations
def test_quaternion_matches_hand_formula_both_orders():
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.normal(size=4)
        expected = _quat_xyzw_to_matrix(q)
        a = RigidTransform.from_quaternion(q)
        b = RigidTransform.from_quaternion(np.roll(q, 1), scalar_first=True)  # (w,x,y,z)
        np.testing.assert_allclose(a.rotation, expected, atol=1e-12)
        np.testing.assert_allclose(b.rotation, expected, atol=1e-12)
        # Round trip, up to the q / -q sign; the returned scalar part is >= 0.
        qa = a.as_quaternion()
        qn = q / np.linalg.norm(q) * np.sign(q[3])
        np.testing.assert_allclose(qa, qn, atol=1e-12)
        np.testing.assert_allclose(a.as_quaternion(scalar_first=True), np.roll(qn, 1), atol=1e-12)


def test_quaternion_rejects_zero():
    with pytest.raises(ValueError, match="not all zero"):
        RigidTransform.from_quaternion([0, 0, 0, 0])


def test_rotvec_radians_and_degrees_match_rodrigues():
    rng = np.random.default_rng(2)
    for _ in range(20):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(0, np.pi - 1e-3)
        expected = _rodrigues(axis, angle)
        a = RigidTransform.from_rotvec(axis * angle, [1, 2, 3])
        b = RigidTransform.from_rotvec_deg(axis * np.degrees(angle), [1, 2, 3])
        np.testing.assert_allclose(a.rotation, expected, atol=1e-12)
        np.testing.assert_allclose(b.rotation, expected, atol=1e-12)
        np.testing.assert_allclose(a.as_rotvec(), axis * angle, atol=1e-9)
        np.testing.assert_allclose(b.as_rotvec_deg(), axis * np.degrees(angle), atol=1e-7)
        assert a.rotation_angle_deg == pytest.approx(np.degrees(angle), abs=1e-9)


@pytest.mark.parametrize("axes", ["xyz", "zyx", "zxz", "yxy", "xzy"])
def test_euler_extrinsic_and_intrinsic_match_elementary_products(axes):
    rng = np.random.default_rng(3)
    angles_deg = rng.uniform(-80, 80, 3)
    mats = [_ELEMENTARY[a](np.radians(v)) for a, v in zip(axes, angles_deg)]
    extrinsic = mats[2] @ mats[1] @ mats[0]  # fixed axes: first rotation applied first
    intrinsic = mats[0] @ mats[1] @ mats[2]  # moving axes
    e = RigidTransform.from_euler_deg(axes, angles_deg, intrinsic=False)
    i = RigidTransform.from_euler_deg(axes, angles_deg, intrinsic=True)
    np.testing.assert_allclose(e.rotation, extrinsic, atol=1e-12)
    np.testing.assert_allclose(i.rotation, intrinsic, atol=1e-12)
    # Round trip back to angles that rebuild the same rotation.
    for t, intr in ((e, False), (i, True)):
        again = RigidTransform.from_euler_deg(axes, t.as_euler_deg(axes, intrinsic=intr),
                                              intrinsic=intr)
        assert rotation_error_deg(t, again) < 1e-9


def test_euler_requires_convention_and_valid_axes():
    with pytest.raises(TypeError):
        RigidTransform.from_euler_deg("xyz", [1, 2, 3])  # intrinsic= is mandatory
    with pytest.raises(ValueError, match="axes"):
        RigidTransform.from_euler_deg("xxz", [1, 2, 3], intrinsic=True)


def test_rotation_angle_is_accurate_near_zero_and_180():
    tiny = RigidTransform.from_rotvec([1e-10, 0, 0])
    assert tiny.rotation_angle_deg == pytest.approx(np.degrees(1e-10), rel=1e-6)
    assert RigidTransform.from_rotvec([0, 0, np.pi]).rotation_angle_deg == pytest.approx(180.0)


# ------------------------------------------------------------------ algebra
def test_composition_inverse_apply_match_numpy_matrices():
    rng = np.random.default_rng(4)
    ra, ta = _random_transform(rng)
    rb, tb = _random_transform(rng)
    a, b = RigidTransform(ra, ta), RigidTransform(rb, tb)
    ma, mb = a.matrix, b.matrix
    np.testing.assert_allclose((a @ b).matrix, ma @ mb, atol=1e-12)
    np.testing.assert_allclose(a.inverse().matrix, np.linalg.inv(ma), atol=1e-12)
    pts = rng.normal(size=(7, 3)) * 50
    homog = np.c_[pts, np.ones(7)] @ (ma @ mb).T
    np.testing.assert_allclose((a @ b).apply(pts), homog[:, :3], atol=1e-9)
    np.testing.assert_allclose(a.apply(pts[0]), (ma @ [*pts[0], 1])[:3], atol=1e-9)
    np.testing.assert_allclose(a.apply_vector(pts), pts @ ra.T, atol=1e-9)


def test_names_propagate_and_mismatched_chain_is_refused():
    frame_to_ras = RigidTransform.from_translation([0, 0, 1], source="frame", target="ras")
    frame_to_robot = RigidTransform.from_translation([1, 0, 0], source="frame", target="robot")
    robot_to_ras = frame_to_ras @ frame_to_robot.inverse()
    assert (robot_to_ras.source, robot_to_ras.target) == ("robot", "ras")
    assert robot_to_ras.name == "robot_to_ras"
    with pytest.raises(ValueError, match="inner spaces differ"):
        frame_to_ras @ frame_to_robot
    # Unnamed transforms never trigger the check.
    anon = RigidTransform.identity()
    assert (frame_to_ras @ anon).source is None
    assert (anon @ frame_to_ras).target is None


def test_is_close_detects_differences():
    a = RigidTransform.from_rotvec_deg([0, 0, 10], [1, 2, 3])
    assert a.is_close(RigidTransform.from_rotvec_deg([0, 0, 10], [1, 2, 3 + 1e-8]))
    assert not a.is_close(RigidTransform.from_rotvec_deg([0, 0, 10], [1, 2, 3.01]))
    assert not a.is_close(RigidTransform.from_rotvec_deg([0, 0, 10.01], [1, 2, 3]))


# ------------------------------------------------------------------ properties
_finite = st.floats(-1.0, 1.0, allow_nan=False)
_quat = st.lists(_finite, min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1)
_trans = st.lists(st.floats(-500, 500, allow_nan=False), min_size=3, max_size=3)


@settings(max_examples=60, deadline=None)
@given(_quat, _trans, _quat, _trans)
def test_group_laws_hold_for_random_transforms(qa, ta, qb, tb):
    a = RigidTransform.from_quaternion(qa, ta)
    b = RigidTransform.from_quaternion(qb, tb)
    # (a b)^-1 = b^-1 a^-1, and a a^-1 = identity, checked via 4x4 numpy algebra.
    np.testing.assert_allclose((a @ b).inverse().matrix,
                               np.linalg.inv(a.matrix @ b.matrix), atol=1e-9)
    assert (a @ a.inverse()).is_identity(tol_mm=1e-9, tol_deg=1e-6)
    # Quaternion and rotation-vector round trips rebuild the same rotation.
    assert RigidTransform.from_quaternion(a.as_quaternion(), ta).is_close(a, 1e-9, 1e-6)
    assert RigidTransform.from_rotvec(a.as_rotvec(), ta).is_close(a, 1e-9, 1e-6)
    # Angle from the trace agrees with the quaternion's: 2 acos(|w|).
    w = abs(np.asarray(qa) / np.linalg.norm(qa))[3]
    assert a.rotation_angle_deg == pytest.approx(np.degrees(2 * np.arccos(min(w, 1.0))), abs=1e-6)


# ------------------------------------------------------------------ LPS / RAS
def test_lps_ras_reexpressions_describe_the_same_physical_points():
    rng = np.random.default_rng(5)
    r, t = _random_transform(rng)
    frame_to_lps = RigidTransform(r, t, "frame", "lps")
    q_frame = rng.normal(size=(5, 3)) * 30
    p_lps = frame_to_lps.apply(q_frame)
    p_ras = p_lps * [-1, -1, 1]  # RAS = LPS with x, y negated, by definition

    frame_to_ras = frame_to_lps.target_lps_to_ras()
    np.testing.assert_allclose(frame_to_ras.apply(q_frame), p_ras, atol=1e-9)
    assert frame_to_ras.name == "frame_to_ras"
    assert frame_to_ras.target_ras_to_lps().is_close(frame_to_lps)

    lps_to_frame = frame_to_lps.inverse()
    ras_to_frame = lps_to_frame.source_lps_to_ras()
    np.testing.assert_allclose(ras_to_frame.apply(p_ras), q_frame, atol=1e-9)
    assert ras_to_frame.name == "ras_to_frame"
    assert ras_to_frame.source_ras_to_lps().is_close(lps_to_frame)

    # A motion in patient space: lps -> lps becomes ras -> ras.
    motion_lps = RigidTransform(*_random_transform(rng), "lps", "lps")
    motion_ras = motion_lps.both_lps_to_ras()
    np.testing.assert_allclose(motion_ras.apply(p_ras), motion_lps.apply(p_lps) * [-1, -1, 1],
                               atol=1e-9)
    assert motion_ras.name == "ras_to_ras"
    np.testing.assert_allclose(motion_ras.matrix, LPS_TO_RAS @ motion_lps.matrix @ LPS_TO_RAS)


def test_lps_ras_conversion_of_the_wrong_side_is_refused():
    frame_to_ras = RigidTransform.identity(source="frame", target="ras")
    with pytest.raises(ValueError, match="already RAS"):
        frame_to_ras.target_lps_to_ras()


# ------------------------------------------------------------------ ITK files
def test_itk_file_read_by_simpleitk_maps_parent_lps_to_flipped_child(tmp_path, sitk):
    """The file holds the from-parent transform in LPS on both sides (Slicer's rule)."""
    rng = np.random.default_rng(6)
    frame_to_ras = RigidTransform(*_random_transform(rng))
    path = tmp_path / "ZFrameToScanner.tfm"
    write_itk_tfm(path, frame_to_ras)
    itk = sitk.ReadTransform(str(path))
    m_inv = np.linalg.inv(frame_to_ras.matrix)  # ras -> frame, independent of the library
    for p_lps in rng.normal(size=(5, 3)) * 80:
        p_ras = D3 @ p_lps
        p_frame = (m_inv @ [*p_ras, 1])[:3]
        np.testing.assert_allclose(itk.TransformPoint(p_lps.tolist()), D3 @ p_frame, atol=1e-9)
    # ...and a file written by SimpleITK itself reads back through read_itk_tfm.
    out = tmp_path / "again.tfm"
    sitk.WriteTransform(itk, str(out))
    assert read_itk_tfm(out).is_close(frame_to_ras, tol_mm=1e-9, tol_deg=1e-9)


def test_read_itk_file_written_by_simpleitk_with_a_centre(tmp_path, sitk):
    rng = np.random.default_rng(7)
    r, t = _random_transform(rng)
    affine = sitk.AffineTransform(3)
    affine.SetMatrix(r.reshape(-1).tolist())
    affine.SetTranslation(t.tolist())
    affine.SetCenter([12.0, -30.0, 45.0])  # exercises FixedParameters
    path = tmp_path / "centered.tfm"
    sitk.WriteTransform(affine, str(path))
    to_parent_ras = read_itk_tfm(path)
    # Slicer semantics: to_parent_ras^-1 (D p_lps) == D * itk(p_lps).
    for p_lps in rng.normal(size=(5, 3)) * 80:
        np.testing.assert_allclose(to_parent_ras.inverse().apply(D3 @ p_lps),
                                   D3 @ np.array(affine.TransformPoint(p_lps.tolist())),
                                   atol=1e-9)


def test_itk_text_of_a_ras_translation_matches_slicer_sign_pattern():
    # Slicer shows a to-parent translation (R 10, A 20, S 30); its .tfm holds the inverse
    # in LPS: -(10, 20, 30) with x and y flipped = (10, 20, -30).
    text = itk_tfm_text(RigidTransform.from_translation([10, 20, 30]))
    assert "Transform: AffineTransform_double_3_3" in text
    params = [float(v) for v in text.split("Parameters: ")[1].split("\n")[0].split()]
    assert params == [1, 0, 0, 0, 1, 0, 0, 0, 1, 10, 20, -30]


_HEAD = "#Insight Transform File V1.0\n"
_AFFINE = "Transform: AffineTransform_double_3_3\n"


@pytest.mark.parametrize(
    "content, words",
    [
        ("hello\n", "not an ITK"),
        (_HEAD + "Transform: BSplineTransform_double_3_3\nParameters: 1\nFixedParameters: 0\n",
         "not supported"),
        (_HEAD + _AFFINE + "Parameters: 2 0 0 0 1 0 0 0 1 0 0 0\nFixedParameters: 0 0 0\n",
         "not rigid"),
        (_HEAD + _AFFINE + "Parameters: 1 0 0\nFixedParameters: 0 0 0\n", "12 Parameters"),
    ],
)
def test_read_itk_bad_files_raise_input_error_naming_file(tmp_path, content, words):
    path = tmp_path / "bad.tfm"
    path.write_text(content)
    with pytest.raises(InputError, match=words) as info:
        read_itk_tfm(path)
    assert "bad.tfm" in str(info.value)


# ------------------------------------------------------------------ README / docs examples
def _run_markdown_examples(text: str, name: str) -> dict:
    """Run every ```python block of ``text`` as one doctest session; return its names."""
    import doctest

    blocks = [b.split("```", 1)[0] for b in text.split("```python")[1:]]
    assert blocks, f"{name}: no python example"
    parser = doctest.DocTestParser()
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    globs: dict = {}
    for i, block in enumerate(blocks):
        test = parser.get_doctest(block, globs, f"{name}-{i}", name, 0)
        assert test.examples
        runner.run(test, clear_globs=False)
        globs = test.globs  # later blocks continue with earlier names
    result = runner.summarize(verbose=False)
    assert result.failed == 0, f"{name}: {result.failed} example(s) failed (see output)"
    assert result.attempted > 5
    return globs


def _repo_file(rel: str) -> str:
    import pathlib

    return (pathlib.Path(__file__).resolve().parents[1] / rel).read_text()


def test_readme_library_example_runs_as_doctest():
    """The README's image -> Z-frame -> robot base example is executed verbatim."""
    readme = _repo_file("README.md")
    section = readme[readme.index("## Library: from image to robot base"):]
    nxt = section.find("\n## ", 5)
    section = section if nxt < 0 else section[:nxt]
    globs = _run_markdown_examples(section, "README.md")
    # Independent check of the chain with plain matrices: robot -> frame -> scanner.
    m = globs["frame_to_scanner"].matrix @ np.linalg.inv(globs["frame_to_robot"].matrix)
    np.testing.assert_allclose(globs["robot_to_scanner"].matrix, m, atol=1e-9)


def test_library_guide_examples_run():
    _run_markdown_examples(_repo_file("docs/library.md"), "docs/library.md")
