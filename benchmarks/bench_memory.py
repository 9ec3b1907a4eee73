"""Peak resident memory of ``localize`` on a 20-slice 256 x 256 volume, and where it goes.

Usage::

    python benchmarks/bench_memory.py [--repeat 3]

Each figure is measured in fresh Python processes (min and max over ``--repeat``; the peak
RSS is the process's own ``VmHWM`` (``/proc/self/status``; ``ru_maxrss`` would report the
parent's size at the fork when that is larger), and ``/proc/self/statm`` gives the
resident size after each step), on:

- a rendered ``paper`` phantom of 20 slices of 256 x 256 (0.5 mm, 2.4 mm slices), written
  as NRRD and as a DICOM series (so that the DICOM reader's imports count too);
- the real 20-slice 256 x 256 scans ``CoverTemplateMasked.nrrd`` (z001) and
  ``BRP2021_2_AX_TSE_T2_COVER_TEMPLATE_z003.nrrd`` (z003) when ``../shared/data/real``
  holds them.

For each: the resident size after importing ``zframe.localization`` and the readers,
after loading, after the first ``zframe.localize`` (and the packages it imported on the
way) and a second; the process's peak then, against issue 21's 150 MB target; what one
localization allocates at its peak (``tracemalloc``, a third call) and the bytes of arrays its result keeps; and, for the
DICOM series, the peak of the command ``zframe localize DIR`` as a process.

The child processes write bytecode to a temporary ``PYTHONPYCACHEPREFIX`` (a warm-up
process first), as an installed package has it, even where ``PYTHONDONTWRITEBYTECODE``
is set.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve()
REPO = HERE.parents[1]
REAL = REPO.parent / "shared" / "data" / "real"
TARGET_MB = 150.0  # issue 21: peak RSS of localize on a 20-slice 256 x 256 volume

_CHILD = r"""
import dataclasses, json, resource, sys, time, tracemalloc
def hwm():  # this process's peak resident size, MB (VmHWM: ru_maxrss would count the parent's at fork)
    return next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM:")) / 1024
def rss():  # resident now and the peak so far, MB
    return (int(open("/proc/self/statm").read().split()[1]) * resource.getpagesize() / 2**20, hwm())
steps = [("start", rss())]
import numpy as np
import zframe, zframe.localization, zframe.io
steps.append(("imports", rss()))
path, frame = sys.argv[1], sys.argv[2]
volume = zframe.load(path)
steps.append(("loaded", rss()))
before = set(sys.modules)
loc = zframe.localize(volume, frame=frame)
lazy = sorted({m.split(".")[0] for m in set(sys.modules) - before})
steps.append(("localized", rss()))
loc = zframe.localize(volume, frame=frame)
steps.append(("localized again", rss()))
peak = hwm()
tracemalloc.start()  # a third call, traced (tracemalloc's own memory is not in the peak above)
loc = zframe.localize(volume, frame=frame)
traced = tracemalloc.get_traced_memory()[1]
tracemalloc.stop()
held, seen = 0, set()
def walk(o):
    global held
    if id(o) in seen:
        return
    seen.add(id(o))
    if isinstance(o, np.ndarray):
        held += o.nbytes
    elif isinstance(o, dict):
        for v in o.values(): walk(v)
    elif isinstance(o, (list, tuple)):
        for v in o: walk(v)
    elif dataclasses.is_dataclass(o) and not isinstance(o, type):
        for f in dataclasses.fields(o): walk(getattr(o, f.name))
walk(loc)
print(json.dumps({"ok": loc.ok, "steps": steps, "peak": peak, "lazy": lazy,
                  "traced": traced, "held": held, "voxels": list(volume.voxels.shape),
                  "dtype": str(volume.voxels.dtype)}))
"""


def _env(cache: str) -> dict:
    env = dict(os.environ, PYTHONPYCACHEPREFIX=cache, MPLBACKEND="Agg")
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + [p for p in [os.environ.get("PYTHONPATH")] if p])
    return env


def _child(path: Path, frame: str, env: dict) -> dict:
    out = subprocess.run([sys.executable, "-c", _CHILD, str(path), frame], capture_output=True, text=True,
                         env=env, check=True).stdout
    return json.loads(out.splitlines()[-1])


_CLI = r"""
import sys
from zframe.cli import main
code = main(sys.argv[1:])
print(next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM:")) / 1024,
      file=sys.stderr)
sys.exit(code)
"""


def _cli_peak(path: Path, frame: str, env: dict) -> float:
    """Peak RSS (MB) of ``zframe localize PATH --frame FRAME`` as a process (its VmHWM at
    the end)."""
    proc = subprocess.run([sys.executable, "-c", _CLI, "localize", str(path), "--frame", frame],
                          capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"zframe localize {path} failed: {proc.stderr[-2000:]}")
    return float(proc.stderr.splitlines()[-1])


_INPUTS = r"""
import sys
from pathlib import Path
import nrrd
import numpy as np
from zframe import phantom as P
from zframe.io import write_dicom_series
tmp = Path(sys.argv[1])
vol = P.render(P.load_scenario("paper", n_slices=20, slice_thickness_mm=2.4), 0).volume
a = vol.affine_kji_to_lps  # columns: slice k, row j, column i, origin (LPS mm)
nrrd.write(str(tmp / "phantom.nrrd"), np.transpose(vol.voxels, (2, 1, 0)).astype(np.float32),
           {"space": "left-posterior-superior", "space directions": np.stack([a[:3, 2], a[:3, 1], a[:3, 0]]),
            "space origin": a[:3, 3], "encoding": "gzip"})
write_dicom_series(vol, tmp / "phantom-dicom")
"""


def _inputs(tmp: Path, env: dict) -> list[tuple[str, Path, str]]:
    """The phantom written as NRRD and DICOM (in a child process: this one stays small)."""
    subprocess.run([sys.executable, "-c", _INPUTS, str(tmp)], env=env, check=True)
    cases = [("phantom 20x256x256 (NRRD)", tmp / "phantom.nrrd", "z001"),
             ("phantom 20x256x256 (DICOM series)", tmp / "phantom-dicom", "z001")]
    for name, frame in (("CoverTemplateMasked.nrrd", "z001"), ("BRP2021_2_AX_TSE_T2_COVER_TEMPLATE_z003.nrrd", "z003")):
        if (REAL / name).is_file():
            cases.append((f"real {name}", REAL / name, frame))
        else:
            print(f"(skipped: {REAL / name} is not there)")
    return cases


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=3, help="fresh processes per case (default 3)")
    args = ap.parse_args(argv)
    load = " ".join(f"{v:.2f}" for v in os.getloadavg())
    print(f"zframe from {REPO}; Python {sys.version.split()[0]}; {args.repeat} fresh processes per case; "
          f"load average {load}; target: peak RSS <= {TARGET_MB:.0f} MB")
    with tempfile.TemporaryDirectory() as tmp:
        env = _env(os.path.join(tmp, "pycache"))
        cases = _inputs(Path(tmp), env)
        _child(cases[0][1], cases[0][2], env)  # warm-up: bytecode written
        for name, path, frame in cases:
            runs = [_child(path, frame, env) for _ in range(args.repeat)]
            peaks = [r["peak"] for r in runs]
            first = runs[0]
            steps = ", ".join(f"{step} {min(r['steps'][i][1][0] for r in runs):.0f}"
                              f" ({min(r['steps'][i][1][1] for r in runs):.0f})" for i, (step, _) in enumerate(first["steps"]))
            print(f"{name}: {first['voxels']} {first['dtype']}, ok={first['ok']}")
            print(f"  peak RSS {min(peaks):.0f}-{max(peaks):.0f} MB: {max(peaks) / TARGET_MB:.2f} x the target")
            print(f"  resident after each step (peak so far), MB (min): {steps}; the first localize imported "
                  f"{', '.join(first['lazy']) or 'nothing'}")
            print(f"  one localization allocates at most {min(r['traced'] for r in runs) / 2**20:.1f} MiB at once "
                  f"(tracemalloc); its result keeps {first['held'] / 1024:.1f} kB of arrays")
            if path.is_dir():
                cli = [_cli_peak(path, frame, env) for _ in range(args.repeat)]
                print(f"  zframe localize DIR as a process: peak RSS {min(cli):.0f}-{max(cli):.0f} MB: "
                      f"{max(cli) / TARGET_MB:.2f} x the target")
    return 0


if __name__ == "__main__":
    sys.exit(main())
