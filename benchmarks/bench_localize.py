"""Localization speed per stage, before and after, and against the 3D Slicer module, in one run.

Usage::

    python benchmarks/bench_localize.py [--runs 15] [--rounds 3] [--before c3bf5da] [--seed 0]

What it measures, every figure in the run that prints it:

- **stages**: :func:`zframe.localize` on the ``paper`` phantom (7 slices of 256 x 256,
  0.5 mm, written as DICOM and loaded back) and on the real 20-slice
  ``CoverTemplateMasked.nrrd``: median and min wall time of each stage of
  ``stages.timings_s`` (``timings_s`` before the pipeline refactor). Each code version
  runs in its own Python process (``PYTHONPATH`` set to it); **before** is ``--before``'s
  ``zframe`` package (``git archive``) (default c3bf5da, the ``integ`` commit the issue-21 detection
  work started from; 57bb2bd is the last commit before issue 20/21's pipeline work), extracted once into
  the cache folder. The two versions alternate ``--rounds`` times so that
  a change of the machine's load hits both alike. The stages after detection are also
  timed as CPU (``time.process_time`` of ``localize_detections`` on each case's own
  detections), which the other processes of a shared machine disturb less than the
  wall times.
- **import**: seconds to import ``zframe.localization`` in a fresh process, each version.
- **3D Slicer**: the ZFrameRegistration module's scripted core, ``Registration.py``'s
  ``ZFrameRegistration.Register()``, timed on CoverTemplateMasked slices 5-11 (7 slices)
  against ``zframe.localize`` on the same slices, alternating in one process. The
  module is read at run time from a local git mirror of
  SNRLab/ZFrameRegistration-ProstateTemplateBiopsy (``--slicer-mirror``, default
  ``../.mirror/SNRLab+ZFrameRegistration-ProstateTemplateBiopsy/repo`` beside the
  repository, or ``$ZFRAME_SLICER_MIRROR``) into the cache folder
  (``~/.cache/zframe-bench``, or ``$ZFRAME_BENCH_CACHE``); it is never copied into this
  repository. Without the mirror the line says so and is skipped.

The load average is printed beside the figures: on a shared machine wall-clock times
vary by 2x, ratios measured in one run hold better.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve()
REPO = HERE.parents[1]
REAL = REPO.parent / "shared" / "data" / "real" / "CoverTemplateMasked.nrrd"
CACHE = Path(os.environ.get("ZFRAME_BENCH_CACHE", Path.home() / ".cache" / "zframe-bench"))
MIRROR = Path(os.environ.get("ZFRAME_SLICER_MIRROR",
                             REPO.parent / ".mirror" / "SNRLab+ZFrameRegistration-ProstateTemplateBiopsy" / "repo"))
SLICER_FILE = "ZFrameRegistrationScripted/ZFrame/Registration.py"
SLICER_CONFIGS = "ZFrameRegistrationScripted/Resources/configs.txt"
#: Issue 21's targets (ms) and the ratio to the Slicer module.
TARGET_MS = {"paper": 15.0, "real": 25.0}
SLICER_TARGET_RATIO = 20.0
#: The Slicer comparison's slices of CoverTemplateMasked (issue 21): 5-11.
SLICER_SLICES = (5, 12)
STAGES = ("detect", "match", "solve", "hypotheses", "consistency", "uncertainty", "judge", "total")


# ---------------------------------------------------------------------- worker side
def _timings(loc) -> dict:
    stages = getattr(loc, "stages", None)
    t = getattr(stages, "timings_s", None)
    return dict(t if t is not None else loc.timings_s)


def _worker(data: Path, runs: int) -> dict:
    """Runs in the process of one code version: import time, then the timed calls."""
    t0 = time.perf_counter()
    from zframe import io as zio
    from zframe.localization import localize

    out = {"import_s": time.perf_counter() - t0, "cases": {}}
    cases = {"paper": (zio.load(data / "paper" / "dicom"), {})}
    if REAL.is_file():
        cases["real"] = (zio.load(REAL), {})
    for name, (vol, kw) in cases.items():
        first = localize(vol, **kw)  # warm-up (its stage times: a fresh process's first call)
        if not first.ok:
            out["cases"][name] = {"error": first.error}
            continue
        rows = [_timings(localize(vol, **kw)) for _ in range(runs)]
        out["cases"][name] = {k: [r.get(k, float("nan")) for r in rows] for k in rows[0]}
        out["cases"][name]["n_slices"] = vol.n_slices
        t = _timings(first)
        out["cases"][name]["first_post_s"] = [t["total"] - t["detect"]]
        out["cases"][name]["post_cpu_s"] = _post_cpu(vol, first, runs)
    return out


def _post_cpu(vol, loc, runs: int) -> list:
    """CPU seconds (this process, ``time.process_time``) of the stages after detection,
    ``localize_detections`` on ``loc``'s own detections, per run: less disturbed by the
    machine's load than the wall times (the other processes' time is not counted)."""
    try:
        from zframe.localization import localize_detections
    except ImportError:  # a version before it
        return []
    out = []
    for _ in range(max(runs, 1)):
        t0 = time.process_time()
        localize_detections(vol, loc.stages.detections, "z001", loc.request)
        out.append(time.process_time() - t0)
    return out


def _run_worker(code: Path, data: Path, runs: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(code))
    res = subprocess.run([sys.executable, str(HERE), "--worker", str(data), "--runs", str(runs)], env=env,
                         capture_output=True, text=True, cwd=str(code), check=False)
    if res.returncode:
        raise SystemExit(f"worker for {code} failed:\n{res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def _import_seconds(code: Path) -> float:
    env = dict(os.environ, PYTHONPATH=str(code))
    cmd = "import time; t = time.perf_counter(); import zframe.localization; print(time.perf_counter() - t)"
    res = subprocess.run([sys.executable, "-c", cmd], env=env, capture_output=True, text=True, check=True,
                         cwd=str(code))
    return float(res.stdout.strip())


# ---------------------------------------------------------------------- the old code
def _worktree(rev: str) -> Path:
    """The ``zframe`` package of ``rev``, extracted once into the cache (``git archive``:
    the repository and its work tree are only read)."""
    full = subprocess.run(["git", "rev-parse", rev], cwd=REPO, capture_output=True, text=True, check=True).stdout.strip()
    path = CACHE / f"zframe-{full[:12]}"
    if not (path / "zframe" / "localization.py").is_file():
        path.mkdir(parents=True, exist_ok=True)
        archive = subprocess.run(["git", "archive", "--format=tar", full, "zframe", "phantoms"], cwd=REPO,
                                 capture_output=True, check=True).stdout
        import tarfile

        with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
            tar.extractall(path, filter="data")
        # The shipped models as the installed package has them (zframe._phantoms).
        (path / "phantoms").rename(path / "zframe" / "_phantoms")
    return path


# ---------------------------------------------------------------------- 3D Slicer
def _slicer_module():
    """``Registration.py`` and the z001 topology from the mirror, via the cache; or (None, why)."""
    if not (MIRROR / "HEAD").exists():
        return None, f"no mirror of the Slicer module at {MIRROR} (set ZFRAME_SLICER_MIRROR)"
    head = subprocess.run(["git", "--git-dir", str(MIRROR), "rev-parse", "HEAD"], capture_output=True, text=True,
                          check=True).stdout.strip()
    folder = CACHE / f"slicer-{head[:12]}"
    target = folder / "Registration.py"
    if not target.is_file():
        folder.mkdir(parents=True, exist_ok=True)
        for path, name in ((SLICER_FILE, "Registration.py"), (SLICER_CONFIGS, "configs.txt")):
            text = subprocess.run(["git", "--git-dir", str(MIRROR), "show", f"HEAD:{path}"], capture_output=True,
                                  text=True, check=True).stdout
            (folder / name).write_text(text)
    spec = importlib.util.spec_from_file_location("slicer_zframe_registration", target)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    topology = None
    for line in (folder / "configs.txt").read_text().splitlines():
        if line.startswith("z001:"):
            topology = json.loads("[" + line.split(":", 1)[1] + "]")
    return (mod, topology, head), None


def _slicer_inputs(vol):
    """The module's inputs from a zframe Volume: voxels as [i = column, j = row, k = slice]
    and the IJK -> RAS matrix (spacing times directions, RAS origin), as the module's
    logic builds them from a Slicer volume node."""
    import numpy as np

    data = np.transpose(np.asarray(vol.voxels), (2, 1, 0))
    o = vol.pixel_to_lps(0, 0, 0)
    m = np.eye(4)
    m[:3, 0] = vol.pixel_to_lps(0, 0, 1) - o  # i: column
    m[:3, 1] = vol.pixel_to_lps(0, 1, 0) - o  # j: row
    m[:3, 2] = vol.pixel_to_lps(1, 0, 0) - o  # k: slice
    m[:3, 3] = o
    return data, np.diag([-1.0, -1.0, 1.0, 1.0]) @ m


def _slicer_line(runs: int) -> list[str]:
    got, why = _slicer_module()
    if got is None:
        return [f"3D Slicer module: skipped ({why})"]
    if not REAL.is_file():
        return [f"3D Slicer module: skipped (no {REAL})"]
    mod, topology, head = got
    import numpy as np

    from zframe import io as zio
    from zframe.localization import localize

    vol = zio.load(REAL)
    data, ijk_to_ras = _slicer_inputs(vol)
    a, b = SLICER_SLICES

    def slicer_once():
        reg = mod.ZFrameRegistration(numFiducials=7)
        reg.SetInputImage(data, ijk_to_ras)
        reg.SetOrientationBase([0.0, 0.0, 0.0, 1.0])
        reg.SetFrameTopology(topology)
        with contextlib.redirect_stdout(io.StringIO()):  # the module prints per slice
            return reg.Register([a, b])

    ok, position, _ = slicer_once()
    loc = localize(vol, slices=f"{a}:{b}")
    from zframe.localization import localize_detections

    ts, tz, tp = [], [], []
    for _ in range(runs):  # alternate, so that the load hits both alike
        t0 = time.perf_counter()
        slicer_once()
        ts.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        localize(vol, slices=f"{a}:{b}")
        tz.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        localize_detections(vol, loc.stages.detections, "z001", loc.request)
        tp.append(time.perf_counter() - t0)
    ms, mz = statistics.median(ts) * 1e3, statistics.median(tz) * 1e3
    lines = [f"3D Slicer ZFrameRegistration (scripted, {head[:7]}) Register() vs zframe.localize, "
             f"{REAL.name} slices {a}-{b - 1}, {runs} alternating runs:",
             f"  Slicer {ms:8.1f} ms median (min {min(ts) * 1e3:.1f}); zframe {mz:7.2f} ms median "
             f"(min {min(tz) * 1e3:.2f}); ratio {ms / mz:.1f}x median, {min(ts) / min(tz):.1f}x min "
             f"(target {SLICER_TARGET_RATIO:.0f}x: {'meets' if ms / mz >= SLICER_TARGET_RATIO else 'misses'})",
             f"  of zframe's time, the stages after detection (localize_detections on the same detections): "
             f"{statistics.median(tp) * 1e3:.2f} ms median (min {min(tp) * 1e3:.2f}); detection is the rest"]
    if ok and loc.ok:
        d = float(np.linalg.norm(np.asarray(position) - loc.frame_to_ras.translation))
        lines.append(f"  both found the frame: their frame origins (RAS) are {d:.2f} mm apart")
    else:
        lines.append(f"  Slicer ok={bool(ok)}, zframe ok={loc.ok}")
    return lines


# ---------------------------------------------------------------------- report
def _stat(values) -> tuple[float, float]:
    ms = [v * 1e3 for v in values if v == v]
    return (statistics.median(ms), min(ms)) if ms else (float("nan"), float("nan"))


def _merge(results: list[dict]) -> dict:
    out: dict = {}
    for r in results:
        for case, d in r["cases"].items():
            c = out.setdefault(case, {})
            for k, v in d.items():
                if isinstance(v, list):
                    c.setdefault(k, []).extend(v)
                else:
                    c[k] = v
    return out


def _table(before: dict, after: dict, case: str) -> list[str]:
    b, a = before.get(case, {}), after.get(case, {})
    if "error" in a or "error" in b or not a:
        return [f"{case}: failed ({a.get('error') or b.get('error') or 'not run'})"]
    lines = [f"{case} ({a.get('n_slices')} slices): ms, median (min) over the runs",
             f"  {'stage':<12} {'before':>17} {'after':>17} {'after/before':>13}"]
    for s in STAGES:
        if s not in a and s not in b:
            continue
        (mb, nb), (ma, na) = _stat(b.get(s, [])), _stat(a.get(s, []))
        ratio = ma / mb if mb == mb and mb > 0 else float("nan")
        lines.append(f"  {s:<12} {mb:9.2f} ({nb:6.2f}) {ma:9.2f} ({na:6.2f}) {ratio:13.2f}")
    tot = _stat(a["total"])[0]
    post = [t - d for t, d in zip(a["total"], a["detect"])]
    lines.append(f"  total after {tot:.2f} ms vs target {TARGET_MS[case]:.0f} ms: "
                 f"{'meets' if tot <= TARGET_MS[case] else 'misses'} it; the stages after detection "
                 f"{_stat(post)[0]:.2f} ms median (min {_stat(post)[1]:.2f}), before "
                 f"{_stat([t - d for t, d in zip(b['total'], b['detect'])])[0]:.2f} ms "
                 f"(min {_stat([t - d for t, d in zip(b['total'], b['detect'])])[1]:.2f})")
    if a.get("post_cpu_s") and b.get("post_cpu_s"):
        (cb, cbn), (ca, can) = _stat(b["post_cpu_s"]), _stat(a["post_cpu_s"])
        lines.append(f"  the stages after detection, CPU (localize_detections on the same detections, process time): "
                     f"before {cb:.2f} ms median (min {cbn:.2f}), after {ca:.2f} ms (min {can:.2f}); "
                     f"after/before {ca / cb:.2f} median, {can / cbn:.2f} min")
    if "first_post_s" in a and "first_post_s" in b:
        lines.append(f"  a fresh process's first call, the stages after detection (one per round): before "
                     f"{_stat(b['first_post_s'])[0]:.1f} ms median, after {_stat(a['first_post_s'])[0]:.1f} ms")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=15, help="timed localize calls per round and version (default 15)")
    ap.add_argument("--rounds", type=int, default=3, help="alternations of before and after (default 3)")
    ap.add_argument("--before", default="c3bf5da", help="git revision of the 'before' code (default c3bf5da)")
    ap.add_argument("--seed", type=int, default=0, help="phantom seed (default 0)")
    ap.add_argument("--no-slicer", action="store_true", help="skip the 3D Slicer comparison")
    ap.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker is not None:
        print(json.dumps(_worker(args.worker, args.runs)))
        return 0

    from zframe import phantom as P

    before_code = _worktree(args.before)
    with tempfile.TemporaryDirectory() as tmp:
        ph = P.render(P.load_scenario("paper"), args.seed)
        P.write_phantom(ph, Path(tmp) / "paper")
        before, after = [], []
        for _ in range(args.rounds):
            before.append(_run_worker(before_code, Path(tmp), args.runs))
            after.append(_run_worker(REPO, Path(tmp), args.runs))
    imports = {name: min(_import_seconds(code) for _ in range(3)) for name, code in
               (("before", before_code), ("after", REPO))}
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"zframe localize speed: before = {args.before} (extracted to {before_code}), after = {REPO}; "
          f"{args.rounds} rounds x {args.runs} runs each, alternating")
    mb, ma = _merge(before), _merge(after)
    for case in ("paper", "real"):
        print("\n".join(_table(mb, ma, case)))
    print(f"import zframe.localization (fresh process, min of 3): before {imports['before'] * 1e3:.0f} ms, "
          f"after {imports['after'] * 1e3:.0f} ms")
    if not args.no_slicer:
        print("\n".join(_slicer_line(args.runs)))
    print(f"system load average (1 min) {os.getloadavg()[0] if hasattr(os, 'getloadavg') else float('nan'):.2f} "
          f"at the end, {load:.2f} after the timed localizations, on {os.cpu_count()} CPUs (wall clock)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
