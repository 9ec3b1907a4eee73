"""How long ``import zframe`` and ``zframe --help`` take, in fresh processes.

Usage::

    python benchmarks/bench_import.py [--repeat 9] [--src PATH]

Prints, over ``--repeat`` fresh interpreter processes each (median and minimum):

- ``import zframe`` as ``python -X importtime`` reports it (the cumulative time of the
  ``zframe`` line: what the package itself costs, interpreter start-up excluded), against
  the 0.2 s target;
- the wall time of ``python -c "import zframe"`` and of ``python -c "pass"`` (start-up);
- the wall time of ``zframe --help`` (the console script, argparse and the parser), and of
  ``python -c "import numpy"`` for scale: a CLI that imported numpy to print its help
  would pay at least that.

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


def _prelude(src: str | None) -> str:
    """Code run first in each process: with ``src``, import zframe from there (an
    editable install's import hook, which would win over ``sys.path``, is set aside)."""
    if not src:
        return ""
    return ("import sys; sys.meta_path[:] = [f for f in sys.meta_path if '__editable__' not in "
            f"getattr(f, '__module__', type(f).__module__)]; sys.path.insert(0, {os.path.abspath(src)!r}); ")


def _wall(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
    return time.perf_counter() - t0


def _importtime(prelude: str) -> float:
    """Cumulative seconds of the ``zframe`` line of ``-X importtime``."""
    proc = subprocess.run([sys.executable, "-X", "importtime", "-c", prelude + "import zframe"],
                          capture_output=True, text=True, check=True)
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
    pre = _prelude(args.src)
    where = subprocess.run([sys.executable, "-c", pre + "import zframe; print(zframe.__file__)"],
                           capture_output=True, text=True, check=True).stdout.strip()
    print(f"zframe from {where}; Python {sys.version.split()[0]}; {args.repeat} fresh processes per figure")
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
    helps = []
    for _ in range(n):
        t0 = time.perf_counter()
        subprocess.run(help_cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=False)
        helps.append(time.perf_counter() - t0)
    print(_row("zframe --help (wall)", helps, label))
    numpy = [_wall([py, "-c", "import numpy"]) for _ in range(n)]
    print(_row('python -c "import numpy" (wall)', numpy,
               f"zframe --help / import numpy: {statistics.median(helps) / statistics.median(numpy):.2f}"))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
