"""Tests of zframe.bench: metrics, relative motion, CSV schema, determinism, report text."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from zframe import bench
from zframe.bench import BenchConfig
from zframe.cli import main
from zframe.transform import RigidTransform

REQUIRED = ("scenario", "trial", "seed", "method", "centre_method", "n_slices", "translation_error_mm",
            "rotation_error_deg", "tre_mm", "ok", "seconds")
NUMERIC = ("translation_error_mm", "rotation_error_deg", "tre_mm", "displacement_error_mm", "angle_error_deg",
           "residual_rms_mm")


def _rigid(rng, angle_deg=None, shift=50.0) -> RigidTransform:
    rv = rng.normal(size=3)
    rv /= np.linalg.norm(rv)
    rv *= np.radians(rng.uniform(1, 170) if angle_deg is None else angle_deg)
    return RigidTransform(Rotation.from_rotvec(rv).as_matrix(), rng.uniform(-shift, shift, 3))


def _h(t: RigidTransform) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = t.rotation, t.translation
    return m


# ----------------------------------------------------------------------- metrics
def test_rotation_angle_matches_scipy_including_tiny_angles():
    rng = np.random.default_rng(0)
    for angle in (1e-4, 0.01, 0.3, 45.0, 120.0, 179.0):
        rv = rng.normal(size=3)
        rv *= np.radians(angle) / np.linalg.norm(rv)
        got = bench.rotation_angle_deg(Rotation.from_rotvec(rv).as_matrix())
        assert got == pytest.approx(angle, rel=1e-7, abs=1e-10)


def test_pose_errors_against_hand_computation():
    rng = np.random.default_rng(1)
    truth = _rigid(rng)
    delta = Rotation.from_rotvec([0.0, np.radians(0.5), 0.0]).as_matrix()
    est = RigidTransform(truth.rotation @ delta, truth.translation + [0.3, -0.4, 0.0])
    target = np.array([0.0, 0.0, 100.0])
    t, r, tre = bench.pose_errors(est, truth, target)
    assert t == pytest.approx(0.5, abs=1e-12)
    assert r == pytest.approx(0.5, abs=1e-9)
    # est(p) - true(p) = R_T (delta - I) p + dt, computed independently.
    want = np.linalg.norm(truth.rotation @ (delta - np.eye(3)) @ target + [0.3, -0.4, 0.0])
    assert tre == pytest.approx(want, abs=1e-10)


def test_default_target_is_100_mm_along_frame_z():
    np.testing.assert_allclose(bench.default_target([1.0, 2.0, 3.0]), [1.0, 2.0, 103.0])
    np.testing.assert_allclose(bench.default_target([0, 0, 0], 50), [0, 0, 50])


def test_summarize_against_numpy():
    x = np.array([0.1, 0.4, 0.2, 0.9, 0.3, 0.25])
    s = bench.summarize(list(x) + [float("nan")])
    assert s.n == 6
    assert s.mean == pytest.approx(x.sum() / 6)
    assert s.sd == pytest.approx(math.sqrt(((x - x.mean()) ** 2).sum() / 5))
    assert s.rms == pytest.approx(math.sqrt((x**2).sum() / 6))
    # 95th percentile, linear interpolation by hand: rank 0.95 * 5 = 4.75 between 0.4 and 0.9.
    assert s.p95 == pytest.approx(0.4 + 0.75 * (0.9 - 0.4))
    assert s.max == 0.9
    empty = bench.summarize([float("nan")])
    assert empty.n == 0 and math.isnan(empty.mean)


# --------------------------------------------------------------- relative motion
def test_relative_motion_is_before_inverse_after():
    rng = np.random.default_rng(2)
    before, move = _rigid(rng), bench.move_transform(((85.0, 0.0, 0.0), 10.0))
    after = before @ move
    m = bench.relative_motion(before, after)
    np.testing.assert_allclose(_h(m), _h(move), atol=1e-10)
    np.testing.assert_allclose(_h(m), np.linalg.inv(_h(before)) @ _h(after), atol=1e-10)


def test_relative_motion_errors_hand_computed():
    rng = np.random.default_rng(3)
    before = _rigid(rng)
    move = bench.move_transform(((85.0, 0.0, 0.0), 15.0))
    after = before @ move
    # Localization errors: a small frame-side error on each scan.
    eb = RigidTransform(Rotation.from_rotvec([0.001, 0.0, 0.002]).as_matrix(), [0.05, 0.0, -0.02])
    ea = RigidTransform(Rotation.from_rotvec([0.0, -0.003, 0.0]).as_matrix(), [0.0, 0.1, 0.03])
    b_est, a_est = before @ eb, after @ ea
    target = np.array([0.0, 0.0, 100.0])
    e = bench.relative_motion_errors(b_est, a_est, move, target)
    # Independent computation with plain 4x4 matrices.
    m_est = np.linalg.inv(_h(b_est)) @ _h(a_est)
    m = _h(move)
    assert e.translation_error_mm == pytest.approx(np.linalg.norm(m_est[:3, 3] - m[:3, 3]), abs=1e-10)
    ang = Rotation.from_matrix(m[:3, :3].T @ m_est[:3, :3]).magnitude()
    assert e.rotation_error_deg == pytest.approx(np.degrees(ang), abs=1e-8)
    p = np.append(target, 1.0)
    assert e.tre_mm == pytest.approx(np.linalg.norm((m_est @ p - m @ p)[:3]), abs=1e-10)
    assert e.displacement_error_mm == pytest.approx(abs(np.linalg.norm(m_est[:3, 3]) - 85.0), abs=1e-10)
    ang_est = np.degrees(Rotation.from_matrix(m_est[:3, :3]).magnitude())
    assert e.angle_error_deg == pytest.approx(abs(ang_est - 15.0), abs=1e-8)
    assert e.translation_error_mm > 0.01  # the perturbation is visible


def test_common_scanner_side_error_cancels_in_relative_motion():
    # The same LPS-side error E on both scans (A_est = E A, B_est = E B) leaves M unchanged.
    rng = np.random.default_rng(4)
    before = _rigid(rng)
    move = bench.move_transform(((85.0, 0.0, 0.0), 0.0))
    err = _rigid(rng, angle_deg=2.0, shift=3.0)
    e = bench.relative_motion_errors(err @ before, err @ (before @ move), move, [0, 0, 100])
    assert e.translation_error_mm < 1e-9 and e.rotation_error_deg < 1e-7 and e.displacement_error_mm < 1e-9


def test_tiny_relative_motion_study_recovers_the_known_moves():
    cfg = BenchConfig(studies=("relative-motion",), trials=1, seed=5, study_spec="relative-motion")
    rows = bench.run_trials(cfg)
    assert {r["condition"] for r in rows} == {"translate 85 mm", "rotate 5 deg", "rotate 10 deg", "rotate 15 deg"}
    assert all(r["error_kind"] == "relative" and r["seed_after"] >= 0 for r in rows)
    ms = [r for r in rows if r["method"] == "multi-slice"]
    assert len(ms) == 4 and all(r["ok"] for r in ms)
    for r in ms:
        assert r["translation_error_mm"] < 0.1
        assert r["displacement_error_mm"] < 0.1
        assert r["rotation_error_deg"] < 0.1 and r["angle_error_deg"] < 0.1
        assert r["displacement_error_mm"] <= r["translation_error_mm"] + 1e-12  # triangle inequality


# ------------------------------------------------------------- seeds and runs
def test_trial_seed_depends_on_seed_study_and_trial_only():
    a = bench.trial_seed(1, "methods", 0)
    assert a == bench.trial_seed(1, "methods", 0)
    others = {bench.trial_seed(2, "methods", 0), bench.trial_seed(1, "flipping", 0), bench.trial_seed(1, "methods", 1)}
    assert a not in others and len(others) == 3


def _comparable(rows):
    return [{k: v for k, v in r.items() if k != "seconds"} for r in rows]


def _same(rows_a, rows_b):
    assert len(rows_a) == len(rows_b)
    for a, b in zip(_comparable(rows_a), _comparable(rows_b)):
        for k in a:
            if isinstance(a[k], float) and math.isnan(a[k]):
                assert math.isnan(b[k]), k
            else:
                assert a[k] == b[k], k


def test_results_do_not_depend_on_worker_count():
    base = dict(studies=("methods",), trials=3, seed=7, study_spec="methods")
    one = bench.run_trials(BenchConfig(workers=1, **base))
    two = bench.run_trials(BenchConfig(workers=2, **base))
    _same(one, two)
    assert len(one) == 3 * len(bench.COMBOS)
    other = bench.run_trials(BenchConfig(workers=1, **{**base, "seed": 8}))
    assert [r["translation_error_mm"] for r in other] != [r["translation_error_mm"] for r in one]


def test_csv_schema_and_outputs(tmp_path):
    out = tmp_path / "run"
    cfg = BenchConfig(studies=("methods",), trials=2, seed=3, study_spec="methods")
    written = bench.run_benchmark(cfg, out)
    for name in ("results.csv", "report.md", "report.html", "methods.png", "methods_distribution.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
        assert name in written
    with (out / "results.csv").open(newline="") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames) == bench.CSV_COLUMNS
        raw = list(reader)
    assert set(REQUIRED) <= set(bench.CSV_COLUMNS)
    assert len(raw) == 2 * len(bench.COMBOS)
    assert {(r["method"], r["centre_method"]) for r in raw} == set(bench.COMBOS)
    assert [int(r["trial"]) for r in raw] == sorted(int(r["trial"]) for r in raw)
    for r in raw:
        assert r["ok"] in ("true", "false") and r["scenario"] == "paper" and int(r["n_slices"]) == 7
        if r["ok"] == "true":
            assert float(r["translation_error_mm"]) >= 0 and float(r["seconds"]) > 0
    # read_csv gives back the rows that were written.
    rows = bench.read_csv(out / "results.csv")
    assert rows[0]["trial"] == 0 and isinstance(rows[0]["ok"], bool)
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html and "src='methods.png'" not in html
    md = (out / "report.md").read_text()
    assert "zframe bench --study methods --scenario paper --trials 2 --seed 3 --workers 1" in md
    assert "numpy" in md and "scipy" in md


def test_rewrite_report_uses_the_stored_numbers(tmp_path):
    out = tmp_path / "run"
    bench.run_benchmark(BenchConfig(studies=("methods",), trials=2, seed=3, study_spec="methods"), out)
    before = (out / "report.md").read_text()
    (out / "report.md").unlink()
    bench.rewrite_report(out)
    after = (out / "report.md").read_text()
    assert "re-rendered from the stored `results.csv`" in after
    # Apart from that note the report is the same: the numbers come from the stored run.
    strip = lambda text: [line for line in text.splitlines() if not line.startswith("Simulated with")]
    assert strip(after) == strip(before)


# -------------------------------------------------------------- report text
def _fake_rows(errors: dict) -> list[dict]:
    rows = []
    for (method, centre), values in errors.items():
        for i, v in enumerate(values):
            rows.append({
                "study": "methods", "condition": "all slices", "parameter": "", "value": float("nan"),
                "scenario": "paper", "trial": i, "seed": i, "seed_after": -1, "method": method,
                "centre_method": centre, "n_slices": 7, "n_slices_used": 7, "error_kind": "absolute",
                "translation_error_mm": v, "rotation_error_deg": v, "tre_mm": v,
                "displacement_error_mm": float("nan"), "angle_error_deg": float("nan"),
                "residual_rms_mm": 0.1, "ok": True, "error": "", "seconds": 0.1,
            })
    return rows


@pytest.mark.parametrize("winner,loser", [("line-fit", "multi-slice"), ("multi-slice", "line-fit")])
def test_report_text_names_the_method_the_numbers_favour(winner, loser):
    rows = _fake_rows({(winner, "flip"): [0.10, 0.20, 0.30], (loser, "flip"): [0.20, 0.30, 0.40]})
    groups = bench.aggregate(rows)
    text = bench.ranking_sentences(groups, rows, "translation_error_mm", "translation", "mm")[0]
    assert text.startswith(f"**{winner}/flip** has the lowest mean translation error, 0.2 mm")
    assert "33.3% lower than the next best" in text and "lower in 3 trials" in text
    h2h = bench.head_to_head(groups, "multi-slice", "line-fit", "flip", "translation_error_mm", "translation", "mm")
    assert h2h.startswith(f"{winner} beats {loser}")


# --------------------------------------------------------------------- CLI
def test_cli_refuses_non_empty_out_without_force(tmp_path, capsys):
    (tmp_path / "keep.txt").write_text("x")
    assert main(["bench", "--trials", "1", "--out", str(tmp_path), "--quiet"]) == 2
    assert "--force" in capsys.readouterr().err
    assert not (tmp_path / "results.csv").exists()


def test_cli_rejects_unknown_study(tmp_path, capsys):
    assert main(["bench", "--study", "nope", "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "unknown study" in capsys.readouterr().err


def test_an_exception_in_localize_is_a_recorded_failure_not_the_end_of_the_run(tmp_path, monkeypatch):
    from zframe import localization

    real = localization.localize

    def flaky(volume, frame, method="multi-slice", **kw):
        if method == "line-fit":
            raise RuntimeError("synthetic crash")
        return real(volume, frame, method=method, **kw)

    monkeypatch.setattr(localization, "localize", flaky)
    out = tmp_path / "run"
    bench.run_benchmark(BenchConfig(studies=("methods",), trials=1, seed=2, study_spec="methods"), out)
    rows = bench.read_csv(out / "results.csv")
    lf = [r for r in rows if r["method"] == "line-fit"]
    assert len(lf) == 2 and all(not r["ok"] and r["error"] == "exception: RuntimeError: synthetic crash" for r in lf)
    assert all(r["ok"] for r in rows if r["method"] != "line-fit")
    md = (out / "report.md").read_text()
    assert "2 of 6 rows failed, 2 of them because `localize` raised an exception" in md
