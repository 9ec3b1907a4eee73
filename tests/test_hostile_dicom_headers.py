"""A DICOM header's size does not become memory: a huge element other than the pixels
(a private OB of 128 MiB, say) stays on disk when zframe reads the file (``zframe.load``,
``zframe track --replay``, ``load_registration``)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

import independent_renderer as ir

REPO = Path(__file__).resolve().parents[1]
BIG = 128 << 20


def _peak_rss_mb(code: str) -> float:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    # VmHWM (peak RSS since exec; ru_maxrss would include the forking parent's)
    peak = "\nprint([int(x.split()[1]) / 1024 for x in open('/proc/self/status') if x.startswith('VmHWM')][0])"
    r = subprocess.run([sys.executable, "-c", code + peak], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    return float(r.stdout.strip().splitlines()[-1])


def test_a_huge_private_element_is_not_read_into_memory(tmp_path):
    import pydicom

    rng = np.random.default_rng(51)
    truth = ir.random_pose(rng)
    slices = ir.slab(truth[:3, 3], (0, 0, 1), (1, 0, 0), 3, shape=(192, 192))
    ir.write_series([(ir.render_slice(s, truth, ir.frame_tubes("z001"), rng), s) for s in slices], tmp_path / "plain")
    (tmp_path / "big").mkdir()
    for f in sorted((tmp_path / "plain").glob("*.dcm")):
        ds = pydicom.dcmread(f)
        if f.name.endswith("0001.dcm"):
            block = ds.private_block(0x0009, "HOSTILE BIG", create=True)
            block.add_new(0x01, "OB", b"\0" * BIG)
        ds.save_as(tmp_path / "big" / f.name)
    load = "import zframe\nv = zframe.load({!r})\nassert v.n_slices == 3"
    replay = "from zframe.tracking.replay import replay_images\nassert len(list(replay_images({!r}))) == 3"
    for code in (load, replay):
        plain = _peak_rss_mb(code.format(str(tmp_path / "plain")))
        big = _peak_rss_mb(code.format(str(tmp_path / "big")))
        assert big - plain < 0.25 * BIG / 2**20, (code, plain, big)  # before: +2x the element
