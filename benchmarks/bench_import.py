"""How long ``import zframe``, ``zframe --help``, the CLI's answers and the QA report take.

Usage::

    python benchmarks/bench_import.py [--repeat 9] [--src PATH]

Prints, over ``--repeat`` fresh interpreter processes each (median and minimum):

- ``import zframe`` as ``python -X importtime`` reports it (the cumulative time of the
  ``zframe`` line: what the package itself costs, interpreter start-up excluded), against
  the 0.2 s target;
- the wall time of ``python -c "import zframe"`` and of ``python -c "pass"`` (start-up);
- the wall time of ``zframe --help`` (the console script, argparse and the parser), and of
  ``python -c "import numpy"`` for scale: a CLI that imported numpy to print its help
  would pay at least that;
- the CLI's answer to a missing path (``zframe localize MISSING``) and to a bad option
  (``--slices 6:2``), against the 0.2 s target, and ``zframe localize`` of the demo's
  DICOM series end to end (a fresh process: imports, loading, localizing, the summary)
  against the 0.5 s target, each as wall and as CPU time (user + system, the figure an
  idle core would show as wall), and beside it the cost of importing that path's
  libraries alone (numpy, pydicom, OpenCV, the scipy subpackages);
- the QA report drawn (``zframe.qa.html_report``, in this process, min of ``--repeat``) of
  the demo and of the real scan ``CoverTemplateMasked.nrrd`` when ``../shared/data/real``
  holds it, against the 0.3 s target.

The machine's load average is printed first: on a shared machine every wall time grows
with it. Every process runs with its bytecode cached (a temporary ``PYTHONPYCACHEPREFIX``
written by a warm-up process), as an installed package has it, even where
``PYTHONDONTWRITEBYTECODE`` is set.

``--src PATH`` measures the zframe package found in PATH instead (e.g. an older checkout:
``--src ../main``), put first on ``sys.path`` (an editable install's import hook set
aside). On a shared machine the wall
times vary with the load; the minimum is the least disturbed figure.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys
import time

TARGET_S = 0.2
ANSWER_TARGET_S = 0.2  # the CLI's answer to a missing path or a bad option
LOCALIZE_TARGET_S = 0.5  # zframe localize of the demo, end to end
REPORT_TARGET_S = 0.3  # the QA report drawn
#: The packages ``zframe localize`` of a DICOM series imports besides zframe (issue 21:
#: pydicom's own imports are the largest part; scipy.special's compiled functions come
#: through zframe.scipy_ufuncs, without the package's array-API layer, which cost 0.15 s;
#: scipy.spatial, which the summary's Euler angles took, and scipy.ndimage are off the
#: path: tests/test_footprint.py guards it, and the line "its libraries" below lists what
#: the process imported).
PATH_LIBRARIES = ("numpy", "pydicom", "cv2", "zframe.scipy_ufuncs")
#: The same with the whole scipy.special package, as the path imported it before, for scale.
PATH_LIBRARIES_BEFORE = ("numpy", "pydicom", "cv2", "scipy.special")
#: Third-party packages whose import the "its libraries" line reports.
_THIRD_PARTY = ("numpy", "scipy", "pydicom", "cv2", "skimage", "matplotlib", "nibabel", "nrrd", "PIL", "tqdm",
                "pynetdicom", "pyigtl")
REAL = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "data", "real",
                    "CoverTemplateMasked.nrrd")


def _prelude(src: str | None) -> str:
    """Code run first in each process: with ``src``, import zframe from there (an
    editable install's import hook, which would win over ``sys.path``, is set aside)."""
    if not src:
        return ""
    return ("import sys; sys.meta_path[:] = [f for f in sys.meta_path if '__editable__' not in "
            f"getattr(f, '__module__', type(f).__module__)]; sys.path.insert(0, {os.path.abspath(src)!r}); ")


#: The child processes' environment: bytecode cached in a temporary PYTHONPYCACHEPREFIX
#: (as an installed package has it: ``pip install`` compiles it, an editable install writes
#: it on first import), even where PYTHONDONTWRITEBYTECODE is set, which would have every
#: process compile zframe's sources again (0.1-0.5 s). Set by ``main``.
_ENV: dict | None = None
#: CPU seconds (user + system) of the last process ``_wall`` ran.
_LAST_CPU = [0.0]


def _wall(cmd: list[str], check: bool = True) -> float:
    """Wall seconds of a fresh process running ``cmd`` (its CPU seconds in ``_LAST_CPU``)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=_ENV)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    _LAST_CPU[0] = usage.ru_utime + usage.ru_stime
    if check and os.waitstatus_to_exitcode(status) != 0:
        raise subprocess.CalledProcessError(os.waitstatus_to_exitcode(status), cmd)
    return wall


def _timed(cmd: list[str], n: int, check: bool = True) -> tuple[list[float], list[float]]:
    """Wall and CPU seconds of ``n`` fresh processes running ``cmd``."""
    walls, cpus = [], []
    for _ in range(n):
        walls.append(_wall(cmd, check))
        cpus.append(_LAST_CPU[0])
    return walls, cpus


def _cli(pre: str, argv: list[str]) -> list[str]:
    """A fresh process running ``zframe ARGV`` (from ``--src`` when given)."""
    return [sys.executable, "-c", pre + f"import sys; from zframe.cli import main; sys.exit(main({argv!r}))"]


def _cli_and_report(pre: str, n: int) -> None:
    """The CLI's answers (fresh processes) and the QA report (in a child process, so that
    ``--src`` applies to it too)."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        demo = os.path.join(tmp, "demo")
        subprocess.run(_cli(pre, ["demo", demo]), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True,
                       env=_ENV)
        dicom = os.path.join(demo, "dicom")
        missing, cpu = _timed(_cli(pre, ["localize", os.path.join(tmp, "no-such-scan")]), n, check=False)
        print(_row("zframe localize MISSING (wall)", missing,
                   f"target {ANSWER_TARGET_S} s: min is {min(missing) / ANSWER_TARGET_S:.2f} x the target"))
        print(_row("  the same, CPU", cpu, f"min is {min(cpu) / ANSWER_TARGET_S:.2f} x the target"))
        bad, cpu = _timed(_cli(pre, ["localize", dicom, "--slices", "6:2"]), n, check=False)
        print(_row("zframe localize DEMO --slices 6:2 (wall)", bad,
                   f"target {ANSWER_TARGET_S} s: min is {min(bad) / ANSWER_TARGET_S:.2f} x the target"))
        print(_row("  the same, CPU", cpu, f"min is {min(cpu) / ANSWER_TARGET_S:.2f} x the target"))
        loc, cpu = _timed(_cli(pre, ["localize", dicom]), n)
        print(_row("zframe localize DEMO (wall, end to end)", loc,
                   f"target {LOCALIZE_TARGET_S} s: min is {min(loc) / LOCALIZE_TARGET_S:.2f} x the target"))
        print(_row("  the same, CPU", cpu, f"min is {min(cpu) / LOCALIZE_TARGET_S:.2f} x the target"))
        # Which libraries that process imported (top-level packages, and scipy's subpackages).
        code = pre + ("import contextlib, io, sys\nfrom zframe.cli import main\n"
                      "with contextlib.redirect_stdout(io.StringIO()):\n"
                      f"    main(['localize', {dicom!r}])\n"
                      "print(' '.join(sorted({m.split('.')[0] for m in sys.modules if not m.startswith('_')}"
                      " | {'.'.join(m.split('.')[:2]) for m in sys.modules if m.startswith('scipy.')"
                      " and not m.split('.')[1].startswith('_')} - ({'scipy.special'} - set(sys.modules))"
                      " | {m for m in sys.modules if m == 'scipy.special._ufuncs'})))\n")
        seen = set(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                                  env=_ENV).stdout.split())
        third = sorted(m for m in seen if m.split(".")[0] in _THIRD_PARTY)
        print(f"{'  its libraries (imported)':38s} {' '.join(third)}")
        # What the libraries that path imports cost alone (numpy, pydicom, OpenCV and the
        # scipy subpackages), in a fresh process: zframe cannot answer in less.
        libs, cpu = _timed([sys.executable, "-c", "import " + ", ".join(PATH_LIBRARIES)], n)
        print(_row("  its libraries alone (wall)", libs, "import " + ", ".join(PATH_LIBRARIES)))
        print(_row("  its libraries alone, CPU", cpu, f"min is {min(cpu) / LOCALIZE_TARGET_S:.2f} x the target"))
        libs_before, cpu_before = _timed([sys.executable, "-c", "import " + ", ".join(PATH_LIBRARIES_BEFORE)], n)
        print(_row("  with all of scipy.special, CPU", cpu_before,
                   f"import {', '.join(PATH_LIBRARIES_BEFORE)}: {min(cpu_before) - min(cpu):+.3f} s (min)"))
        code = pre + (
            "import sys, time, zframe\nfrom zframe.qa import html_report\n"
            f"for path in {[dicom] + ([REAL] if os.path.exists(REAL) else [])!r}:\n"
            "    v = zframe.load(path); loc = zframe.localize(v); html_report(v, loc)\n"
            "    ts = []\n"
            f"    for _ in range({n}):\n"
            "        t0 = time.perf_counter(); page = html_report(v, loc); ts.append(time.perf_counter() - t0)\n"
            "    print(path, min(ts), sorted(ts)[len(ts) // 2], len(page))\n")
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                             env=_ENV).stdout
        for line in out.splitlines():
            path, best, median, size = line.rsplit(" ", 3)
            name = "demo" if path == dicom else os.path.basename(path)
            print(f"{'QA report of ' + name + ' (in process)':38s} median {float(median):7.3f} s   min "
                  f"{float(best):7.3f} s   target {REPORT_TARGET_S} s: min is {float(best) / REPORT_TARGET_S:.2f} x "
                  f"the target; {int(size) // 1024} kB")


def _importtime(prelude: str) -> float:
    """Cumulative seconds of the ``zframe`` line of ``-X importtime``."""
    proc = subprocess.run([sys.executable, "-X", "importtime", "-c", prelude + "import zframe"],
                          capture_output=True, text=True, check=True, env=_ENV)
    for line in proc.stderr.splitlines():
        m = re.match(r"import time:\s*(\d+)\s*\|\s*(\d+)\s*\|\s*zframe$", line)
        if m:
            return int(m.group(2)) / 1e6
    raise RuntimeError("no 'zframe' line in the -X importtime output")


def _row(name: str, values: list[float], note: str = "") -> str:
    return f"{name:38s} median {statistics.median(values):7.3f} s   min {min(values):7.3f} s   {note}"


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=9, help="fresh processes per figure (default 9)")
    ap.add_argument("--src", help="measure the zframe package in this folder (default: the installed one)")
    args = ap.parse_args(argv)
    import tempfile

    global _ENV
    cache = tempfile.mkdtemp(prefix="zframe-bench-pycache-")
    _ENV = dict(os.environ, PYTHONPYCACHEPREFIX=cache)
    no_bytecode = _ENV.pop("PYTHONDONTWRITEBYTECODE", None)
    pre = _prelude(args.src)
    subprocess.run([sys.executable, "-c", pre + "import zframe.localization, zframe.cli, zframe.report, zframe.qa"],
                   check=True, env=_ENV)  # the warm-up: bytecode written once
    where = subprocess.run([sys.executable, "-c", pre + "import zframe; print(zframe.__file__)"],
                           capture_output=True, text=True, check=True, env=_ENV).stdout.strip()
    load = " ".join(f"{v:.2f}" for v in os.getloadavg())
    print(f"zframe from {where}; Python {sys.version.split()[0]}; {args.repeat} fresh processes per figure; "
          f"load average {load} on {os.cpu_count()} cores; bytecode cached in {cache}"
          + (" (PYTHONDONTWRITEBYTECODE was set here: lifted for the measured processes)" if no_bytecode else ""))
    n = args.repeat
    imp = [_importtime(pre) for _ in range(n)]
    print(_row("import zframe (-X importtime)", imp,
               f"target {TARGET_S} s: median is {statistics.median(imp) / TARGET_S:.2f} x the target"))
    py = sys.executable
    start = [_wall([py, "-c", "pass"]) for _ in range(n)]
    wall = [_wall([py, "-c", pre + "import zframe"]) for _ in range(n)]
    print(_row('python -c "pass" (start-up)', start))
    print(_row('python -c "import zframe" (wall)', wall,
               f"{statistics.median(wall) - statistics.median(start):+.3f} s over start-up"))
    script = shutil.which("zframe")
    if args.src or not script:
        help_cmd = [py, "-c", pre + "import sys; sys.argv = ['zframe', '--help']; from zframe.cli import main; main()"]
        label = "python -c ... main(['--help'])"
    else:
        help_cmd, label = [script, "--help"], script
    helps = [_wall(help_cmd, check=False) for _ in range(n)]
    print(_row("zframe --help (wall)", helps, label))
    numpy = [_wall([py, "-c", "import numpy"]) for _ in range(n)]
    print(_row('python -c "import numpy" (wall)', numpy,
               f"zframe --help / import numpy: {statistics.median(helps) / statistics.median(numpy):.2f}"))
    # The commands read the shipped scenarios, which an editable install maps in with its
    # import hook: keep the hook there, with SRC first on sys.path (the zframe package).
    _cli_and_report(f"import sys; sys.path.insert(0, {os.path.abspath(args.src)!r}); " if args.src else "", n)
    shutil.rmtree(cache, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
