"""What a localization costs the process beyond its own work: the modules it imports and
its peak memory (issue 21).

The distribution functions and the fixed quasi-random sample that the pipeline takes
from scipy.special and numpy instead of scipy.stats must be scipy.stats' own, bit for
bit (so no figure moves); the localize path must not import what it does not use; and
the peak resident memory of ``localize`` on a 20-slice 256 x 256 volume is bounded (each
in a fresh subprocess: memory, unlike wall-clock time, is deterministic enough to test).
"""

from __future__ import annotations

import numpy as np


def test_the_fixed_tre_sample_is_scipys_scrambled_sobol_bit_for_bit():
    from scipy.stats import norm, qmc

    from zframe import uncertainty

    u = qmc.Sobol(3, scramble=True, seed=20240611).random(uncertainty._N_QUANTILE_SAMPLES)
    mine = uncertainty._sobol_sample()
    assert mine.dtype == u.dtype and mine.shape == u.shape
    assert np.array_equal(mine, u)
    z = norm.ppf(np.clip(u, 1e-12, 1 - 1e-12))
    assert np.array_equal(uncertainty._normal_samples_sq(), z * z)


def test_the_tail_probabilities_are_scipy_stats_bit_for_bit():
    from scipy import stats

    from zframe.distributions import chi2_sf, f_sf

    rng = np.random.default_rng(21)
    x = np.concatenate([rng.exponential(4.0, 4000), rng.uniform(0, 1e-3, 200),
                        [0.0, -0.0, -1e-17, -3.0, np.inf, np.nan, 1e-300, 1e300]])

    def same(a, b):
        return bool(np.all((a == b) | (np.isnan(a) & np.isnan(b))))

    for df in (1, 2, 3, 6, 13, 40, 266, 2.5):
        assert same(chi2_sf(x, df), stats.chi2.sf(x, df)), df
        for dfd in (1, 4, 7.5, 30, 1000, 1e7):
            assert same(f_sf(x, df, dfd), stats.f.sf(x, df, dfd)), (df, dfd)
    # the scalar calls of the tracker and the update (float in, float out)
    assert float(chi2_sf(17.3, 14)) == float(stats.chi2.sf(17.3, 14))
    assert float(f_sf(2.2, 6, 31.0)) == float(stats.f.sf(2.2, 6, 31.0))


# ---------------------------------------------------------------- what a localization costs the process

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REAL = Path(os.environ.get("ZFRAME_REAL_DATA", Path(__file__).resolve().parents[2] / "shared" / "data" / "real"))
ROOT = Path(__file__).resolve().parents[1]

#: Modules a localization from a NRRD or NIfTI volume has no use for: the plotting stack
#: (only the QA report draws), scipy's statistics and optimizers (the pipeline takes its
#: tail probabilities from scipy.special and solves by its own Levenberg-Marquardt),
#: pydicom (a DICOM input's reader only), and the parts of zframe that are not on the
#: path (report drawing, phantoms, studies, the node, the tracker).
NOT_ON_THE_PATH = ("matplotlib", "scipy.stats", "scipy.optimize", "pydicom", "zframe.qa", "zframe.figures",
                   "zframe.phantom", "zframe.bench", "zframe.scanner", "zframe.tracking", "zframe.calibration")

# One fresh interpreter for every case: each volume loaded and localized once (caches and
# lazy imports filled), then again under tracemalloc (every numpy allocation is traced);
# what the process imported is read before the last case, which makes localize keep a
# float64 copy of the volume on its result (the guard's own check that it can fail).
_CHILD = r"""
import dataclasses, json, sys, tracemalloc
import numpy as np
import zframe
import zframe.localization as L


def footprint(path, frame):
    volume = zframe.load(path)
    loc = zframe.localize(volume, frame=frame)
    tracemalloc.start()
    loc = zframe.localize(volume, frame=frame)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    arrays, seen = [], set()

    def walk(o, where):
        if id(o) in seen:
            return
        seen.add(id(o))
        if isinstance(o, np.ndarray):
            arrays.append((where, list(o.shape), int(o.nbytes), o is volume.voxels or o.base is volume.voxels))
        elif isinstance(o, dict):
            for k, v in o.items():
                walk(v, f"{where}[{k!r}]")
        elif isinstance(o, (list, tuple)):
            for i, v in enumerate(o):
                walk(v, f"{where}[{i}]")
        elif dataclasses.is_dataclass(o) and not isinstance(o, type):
            for f in dataclasses.fields(o):
                walk(getattr(o, f.name), f"{where}.{f.name}")

    walk(loc, "loc")
    return {"ok": loc.ok, "peak": peak, "arrays": arrays, "voxels": int(volume.voxels.size),
            "shape": list(volume.voxels.shape)}


cases = json.loads(sys.argv[1])
out = {name: footprint(path, frame) for name, path, frame in cases}
out["modules"] = sorted(sys.modules)
_localize = L._localize


def leaky(volume, *a, **k):  # keeps a float64 copy of the volume on the result
    copy = np.asarray(volume.voxels, np.float64) * 1.0
    loc = _localize(volume, *a, **k)
    return dataclasses.replace(loc, stages=dataclasses.replace(loc.stages, timings_s=dict(loc.stages.timings_s,
                                                                                          leaked=copy)))


L._localize = leaky
out["leaky"] = footprint(cases[0][1], cases[0][2])
print(json.dumps(out))
"""

_REAL_CASES = (("CoverTemplateMasked.nrrd", "z001"), ("BRP2021_2_AX_TSE_T2_COVER_TEMPLATE_z003.nrrd", "z003"))


@pytest.fixture(scope="module")
def footprints(tmp_path_factory) -> dict:
    """What localize imports, keeps and allocates on 20-slice 256 x 256 volumes: a phantom
    of the z001 frame (the issue's size) written as NRRD in LPS (nibabel, a NIfTI reader,
    imports pydicom itself) and checked to load back as rendered, and the two real scans
    when present; one child process for all."""
    import nrrd

    import zframe
    from zframe import phantom as P

    vol = P.render(P.load_scenario("paper", n_slices=20, slice_thickness_mm=2.4), 0).volume
    assert vol.voxels.shape == (20, 256, 256)
    a = vol.affine_kji_to_lps  # columns: slice k, row j, column i, origin (LPS mm)
    path = tmp_path_factory.mktemp("footprint") / "twenty.nrrd"
    nrrd.write(str(path), np.transpose(vol.voxels, (2, 1, 0)).astype(np.float32),
               {"space": "left-posterior-superior", "space directions": np.stack([a[:3, 2], a[:3, 1], a[:3, 0]]),
                "space origin": a[:3, 3], "encoding": "gzip"})
    back = zframe.load(path)
    assert np.array_equal(back.voxels, vol.voxels.astype(np.float32))
    assert np.allclose(back.affine_kji_to_lps, a, atol=1e-9)
    cases = [("phantom", str(path), "z001")] + [(name, str(REAL / name), frame) for name, frame in _REAL_CASES
                                                 if (REAL / name).is_file()]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT)] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    proc = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(cases)], capture_output=True, text=True,
                          env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.splitlines()[-1])


def _cases():
    yield pytest.param("phantom", id="phantom-20x256x256")
    for name, _ in _REAL_CASES:
        yield pytest.param(name, id=name, marks=pytest.mark.skipif(
            not (REAL / name).is_file(), reason=f"the real scan {name} is not in {REAL}"))


def test_a_localization_imports_only_what_it_needs(footprints):
    loaded = [m for m in footprints["modules"] if any(m == bad or m.startswith(bad + ".") for bad in NOT_ON_THE_PATH)]
    assert loaded == [], f"localizing NRRD volumes imported {loaded}"


_UFUNCS = r"""
import json, sys, threading
order = sys.argv[1]
if order == "scipy-first":
    import scipy.special
seen = {}
if order == "concurrent":  # another thread imports scipy.special while zframe loads the extension
    def other():
        import scipy.special as s
        seen["other"] = hasattr(s, "fdtrc") and hasattr(s, "logsumexp")
    t = threading.Thread(target=other)
    t.start()
import zframe.consistency, zframe.distributions, zframe.uncertainty
from zframe import scipy_ufuncs as z
if order == "concurrent":
    t.join()
seen["package_before"] = "scipy.special" in sys.modules and order == "zframe-first"
import scipy.special as s
seen["same"] = {n: getattr(s, n) is getattr(z, n) for n in z.__all__}
seen["complete"] = all(hasattr(s, n) for n in ("logsumexp", "softmax", "gammaln", "erf", "ndtr"))
seen["consistency"] = zframe.consistency.fdtrc is s.fdtrc and zframe.distributions.chdtrc is s.chdtrc
print(json.dumps(seen))
"""


@pytest.mark.parametrize("order", ["zframe-first", "scipy-first", "concurrent"])
def test_the_pipelines_special_functions_are_scipy_specials_own_ufuncs(order):
    """zframe.scipy_ufuncs loads scipy.special's compiled functions without the package
    (whose array-API layer cost 0.15 s of CPU): they are the very objects
    ``scipy.special`` exports, whichever of the two is imported first or when another
    thread imports scipy.special meanwhile, and that package is whole afterwards."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT)] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    proc = subprocess.run([sys.executable, "-c", _UFUNCS, order], capture_output=True, text=True, env=env,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.splitlines()[-1])
    assert got["package_before"] is False, "importing the pipeline imported the scipy.special package"
    assert all(got["same"].values()) and len(got["same"]) == 6, got["same"]
    assert got["complete"] and got["consistency"], got
    assert got.get("other", True) is True, got


@pytest.mark.parametrize("name", list(_cases()))
def test_a_localization_keeps_and_allocates_no_image(name, footprints):
    """Issue 21's memory target (peak RSS of localize on a 20-slice 256 x 256 volume <= 150 MB,
    benchmarks/bench_memory.py measures it) guarded by what decides it and does not vary
    with the machine: the arrays the result keeps and the memory one localization
    allocates at its peak (tracemalloc); the modules, in the test above."""
    got = footprints[name]
    assert got["ok"], name
    assert got["shape"][0] == 20 and got["shape"][1:] == [256, 256]
    # The result keeps the pose, centres and figures, not images: no array as large as a
    # slice, none of the volume's own voxels, and all together less than one slice's bytes.
    slice_px = got["shape"][1] * got["shape"][2]
    big = [a for a in got["arrays"] if a[2] >= slice_px or a[3]]
    assert big == [], f"the result holds image-sized arrays: {big}"
    held = sum(a[2] for a in got["arrays"])
    assert held < 4 * slice_px, f"the result holds {held} bytes of arrays"
    # One localization never allocates as much as a float64 copy of the volume at once
    # (slices are detected one at a time; the stages after detection work on centres).
    assert got["peak"] < 8 * got["voxels"], (
        f"localize allocated {got['peak'] / 2**20:.1f} MiB at its peak, a float64 copy of the volume is "
        f"{8 * got['voxels'] / 2**20:.1f} MiB")


def test_the_footprint_guard_sees_a_float64_copy_kept_on_the_result(footprints):
    """The guard above can fail: the same child, with localize made to keep a float64 copy
    of the volume on its result, reports the copy (the kept array and the traced peak)."""
    got = footprints["leaky"]
    assert got["peak"] >= 8 * got["voxels"]
    assert any(a[2] >= 8 * got["voxels"] for a in got["arrays"])


_ANSWER = r"""
import json, sys
from zframe.cli import main
code = main(sys.argv[1:])
print(json.dumps({"code": code, "modules": sorted(sys.modules)}))
"""


def _unreadable_inputs(tmp_path: Path):
    nifti = tmp_path / "not-a-scan.nii"
    nifti.write_bytes(b"not a nifti header" * 30)
    folder = tmp_path / "no-dicom"
    folder.mkdir()
    (folder / "a.dcm").write_bytes(b"garbage, not DICOM")
    nrrd = tmp_path / "truncated.nrrd"
    nrrd.write_text("NRRD0004\ntype: float\ndimension: 3\nsizes: 64 64 4\nencoding: raw\nspace: left-posterior-superior\n"
                    "space directions: (1,0,0) (0,1,0) (0,0,2)\nspace origin: (0,0,0)\n\n" + "x" * 100)
    return {"NIfTI": nifti, "DICOM folder": folder, "NRRD": nrrd}


def test_an_unreadable_scan_is_answered_before_the_pipeline_is_imported(tmp_path):
    """``zframe localize`` of a file it cannot read (not a NIfTI, a folder without DICOM,
    an NRRD shorter than its header says) answers exit 2 having imported only the readers:
    not the pipeline, OpenCV or (but for nibabel's own import) scipy: 0.3-0.5 s of CPU
    and 30-40 MB less than when the pipeline came first (issue 21)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT)] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    for what, path in _unreadable_inputs(tmp_path).items():
        proc = subprocess.run([sys.executable, "-c", _ANSWER, "localize", str(path)], capture_output=True,
                              text=True, env=env, timeout=300)
        got = json.loads(proc.stdout.splitlines()[-1])
        assert got["code"] == 2, (what, proc.stderr)
        assert "zframe: error:" in proc.stderr and str(path.name) in proc.stderr, (what, proc.stderr)
        # (nibabel, the NIfTI reader, imports scipy itself)
        libraries = ("cv2", "skimage", "matplotlib") + (() if what == "NIfTI" else ("scipy",))
        heavy = [m for m in got["modules"] if m.split(".")[0] in libraries
                 or m in ("zframe.localization", "zframe.pipeline", "zframe.detection", "zframe.report")]
        assert heavy == [], f"{what}: the answer imported {heavy[:8]}"


def test_the_matchers_stretch_check_is_lapacks_at_its_limits():
    """matching._plausible_stretch (closed-form 2 x 2 singular values, LAPACK near a limit)
    gives numpy.linalg.svd's mask exactly, also for maps whose singular values sit on the
    limits or within a few ulps of them, mirrored maps, and degenerate ones."""
    from zframe.matching import MatchParams, _plausible_stretch

    rng = np.random.default_rng(21)
    limit = MatchParams().max_stretch
    near = []
    for s in (limit, 1.0 / limit):
        for k in range(-6, 7):
            near.append(s + k * np.spacing(s))
    big = rng.choice(near + list(rng.uniform(0.3, 2.5, 40)), 4000)
    small = np.minimum(big, rng.choice(near + list(rng.uniform(0.3, 2.5, 40)), 4000))
    a, b = rng.uniform(0, 2 * np.pi, (2, 4000))
    rot = lambda t: np.stack([np.stack([np.cos(t), -np.sin(t)], -1), np.stack([np.sin(t), np.cos(t)], -1)], -2)
    m = rot(a) @ (np.eye(2) * np.stack([big, small], -1)[:, None, :]) @ rot(b)
    m[::7, :, 0] *= -1  # mirrored
    m = np.concatenate([m, np.zeros((3, 2, 2)), np.ones((3, 2, 2)), rng.normal(size=(2000, 2, 2))])
    sv = np.linalg.svd(m, compute_uv=False)
    for lim in (limit, 1.25, 2.0):
        want = (sv[:, 0] <= lim) & (sv[:, 1] >= 1.0 / lim)
        assert np.array_equal(_plausible_stretch(m, lim), want), lim


def test_the_pipeline_imports_without_scipy_spatial():
    """``import zframe.localization`` (a tracker's, a node's or a script's first line) does
    not import scipy.spatial: RigidTransform imports scipy's Rotation only for the
    conversions that need it (quaternions, rotation vectors, Euler angles), which the
    pipeline does not call (0.14 s of CPU and 11 MB here)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT)] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    code = "import json, sys, zframe.localization; print(json.dumps(sorted(sys.modules)))"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    modules = json.loads(proc.stdout.splitlines()[-1])
    assert [m for m in modules if m.startswith("scipy.spatial")] == []
    assert [m for m in modules if m.split(".")[0] in ("matplotlib", "skimage", "pydicom", "nibabel")] == []


def test_the_matchers_written_out_products_are_einsums_bit_for_bit():
    """matching._affine_from_triples and _map_points write numpy.einsum's sums out term by
    term (half its cost): the same bits on random patterns, so no label moves."""
    from itertools import permutations

    from zframe.matching import _affine_from_triples, _map_points

    rng = np.random.default_rng(7)
    for _ in range(200):
        n = int(rng.integers(3, 16))
        pts = rng.normal(0, 30, (n, 2))
        image3 = pts[np.array(list(permutations(range(n), 3)))]
        model3 = rng.normal(0, 30, (3, 2))
        inv = np.linalg.inv(np.hstack([model3, np.ones((3, 1))]))
        aff = _affine_from_triples(model3, image3)
        assert np.array_equal(aff, np.transpose(np.einsum("ij,tjk->tik", inv, image3), (0, 2, 1)))
        xy = rng.normal(0, 40, (int(rng.integers(1, 6)), 2))
        assert np.array_equal(_map_points(aff, xy), np.einsum("tij,pj->tpi", aff[:, :, :2], xy) + aff[:, None, :, 2])


#: What ``zframe localize`` of a DICOM series (the README's demo command) has no use for:
#: scipy.spatial (the summary's Euler angles are written out in zframe.report: its k-d
#: trees, Delaunay and scipy.linalg cost about 0.1 s of CPU), the other image readers'
#: libraries, scipy's statistics and optimizers, the detectors' fallbacks
#: (scikit-image, scipy.ndimage: a clean phantom never needs them) and the plotting stack.
#: scipy.special's array-API layer is off it too (zframe.scipy_ufuncs loads the compiled
#: functions alone: the package itself cost 0.15 s of CPU, numpy.f2py, numpy.testing and
#: unittest among it); the exact name "scipy.special" is checked below.
NOT_ON_THE_CLI_PATH = ("scipy.spatial", "scipy.linalg", "scipy.stats", "scipy.optimize", "scipy.ndimage",
                       "skimage", "matplotlib", "nibabel", "nrrd", "zframe.qa", "zframe.figures",
                       "zframe.phantom", "zframe.bench", "zframe.scanner", "zframe.calibration",
                       "zframe.tracking.tracker", "zframe.tracking.replay",
                       "scipy._lib._array_api", "scipy._lib.array_api_compat", "scipy.special._support_alternative_backends",
                       "numpy.f2py", "numpy.testing", "unittest")


def test_zframe_localize_of_the_demo_series_imports_only_what_it_needs(tmp_path):
    """``zframe localize DEMO_DICOM`` (a fresh process, as the README runs it) localizes
    and prints its summary, Euler angles included, without importing the modules above
    (issue 21: the demo end to end in <= 0.5 s; benchmarks/bench_import.py times it)."""
    from zframe import phantom as P
    from zframe.io import write_dicom_series
    from zframe.report import rotation_angles_deg

    ph = P.render(P.load_scenario("paper"), 0)
    write_dicom_series(ph.volume, tmp_path / "dicom", uid_seed=0)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT)] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    proc = subprocess.run([sys.executable, "-c", _ANSWER, "localize", str(tmp_path / "dicom")], capture_output=True,
                          text=True, env=env, timeout=300)
    got = json.loads(proc.stdout.splitlines()[-1])
    assert got["code"] == 0, proc.stderr[-3000:]
    assert "about LPS x, y, z (DICOM)" in proc.stdout
    lps = [float(v) for v in proc.stdout.split("about LPS x, y, z (DICOM):")[1].split("\n")[0].split()]
    assert np.allclose(lps, rotation_angles_deg(ph.frame_to_lps.rotation), atol=0.05), lps
    loaded = [m for m in got["modules"] if any(m == bad or m.startswith(bad + ".") for bad in NOT_ON_THE_CLI_PATH)]
    assert "scipy.special" not in got["modules"], "zframe localize of a DICOM series imported the scipy.special package"
    assert loaded == [], f"zframe localize of a DICOM series imported {loaded}"


def test_the_summarys_euler_angles_are_scipys():
    """zframe.report.rotation_angles_deg (written out, without scipy.spatial) gives
    ``Rotation.as_euler("xyz", degrees=True)``: on random rotations, near and at gimbal
    lock (+-90 deg about y, where scipy sets the angle about z to 0), and at the
    identity and half turns."""
    import warnings

    from scipy.spatial.transform import Rotation

    from zframe.report import rotation_angles_deg

    def scipy_deg(m):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # scipy's gimbal-lock warning
            return Rotation.from_matrix(m).as_euler("xyz", degrees=True)

    for m in Rotation.random(3000, random_state=21).as_matrix():
        assert np.allclose(rotation_angles_deg(m), scipy_deg(m), rtol=0, atol=1e-9)
    rng = np.random.default_rng(21)
    cases = [[0, 0, 0], [180, 0, 0], [0, 0, 180], [0, 180, 0], [-170, 45, 170]]
    for y in (90, -90, 89.99999, -89.99999, 89.9, -89.9):
        cases += [[x, y, z] for x, z in rng.uniform(-180, 180, (20, 2))]
    for angles in cases:
        m = Rotation.from_euler("xyz", angles, degrees=True).as_matrix()
        mine = rotation_angles_deg(m)
        # the same rotation, and scipy's angles (the about-x and about-z angles to 1e-6 deg
        # within 1e-5 deg of gimbal lock, where only their sum or difference is defined)
        assert np.allclose(Rotation.from_euler("xyz", mine, degrees=True).as_matrix(), m, atol=1e-12), angles
        d = (mine - scipy_deg(m) + 180) % 360 - 180
        assert np.abs(d).max() < 1e-6, (angles, mine, scipy_deg(m))


_BLAS = r"""
import json, os, sys
from zframe.cli import main
code = main(sys.argv[1:])
import numpy  # noqa: F401
print(json.dumps({"code": code, "blas": os.environ.get("OPENBLAS_NUM_THREADS")}))
"""


@pytest.mark.parametrize("user", [None, "2"])
def test_a_fresh_zframe_process_runs_openblas_on_one_thread_unless_told(tmp_path, user):
    """``zframe localize`` in a fresh process sets OpenBLAS to one thread before numpy is
    imported (its idle threads spun beside the pipeline's small products: 0.25 s of CPU
    on the demo, no wall time), and leaves a user's own OPENBLAS_NUM_THREADS alone."""
    from zframe import phantom as P
    from zframe.io import write_dicom_series

    write_dicom_series(P.render(P.load_scenario("paper", n_slices=4), 0).volume, tmp_path / "dicom", uid_seed=0)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT)] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    env.pop("OPENBLAS_NUM_THREADS", None)
    if user is not None:
        env["OPENBLAS_NUM_THREADS"] = user
    proc = subprocess.run([sys.executable, "-c", _BLAS, "localize", str(tmp_path / "dicom")], capture_output=True,
                          text=True, env=env, timeout=300)
    got = json.loads(proc.stdout.splitlines()[-1])
    assert got["code"] in (0, 1), proc.stderr[-3000:]
    assert got["blas"] == (user or "1"), got
