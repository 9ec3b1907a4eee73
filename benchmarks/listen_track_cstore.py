"""The C-STORE round trip of ``zframe listen`` with and without ``--track``.

The node's C-STORE handler only queues a stored instance for the tracker (it never
waits for it): this measures that the round trip a sender sees (request sent ->
response received, pynetdicom's client over loopback) is the same with the tracker
running, also when instances come faster than it tracks them (back to back: the
tracker falls behind and drops the oldest waiting ones, counted).

Each run pushes a moving-phantom series (``zframe.phantom.trajectory``, 11 images,
192 x 192) ``--copies`` times back to back over one association, each copy a new series
(new UIDs), to a fresh node; the two modes alternate, ``--runs`` times each. Printed:
the round trip's median / p95 / max (ms) per mode over all C-STOREs, their ratio, and
the tracker's counts. Wall-clock figures on a shared machine: read them with ``uptime``.

    python benchmarks/listen_track_cstore.py [--runs 3] [--copies 4]
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _series(root: Path, copies: int) -> list[list]:
    import pydicom
    from pydicom.uid import generate_uid

    from zframe.phantom.trajectory import render_trajectory, write_trajectory

    traj = [{"kind": "still", "images": 6}, {"kind": "step", "shift_mm": [1.0, 0.0, 0.0], "rotate_deg": [0, 0, 0]},
            {"kind": "still", "images": 5}]
    tp = render_trajectory("paper", traj, seed=4, rows=192, cols=192, n_slices=5)
    files = write_trajectory(tp, root / "moving")["dicom"]
    out = []
    for _ in range(copies):
        series = generate_uid()
        group = []
        for f in files:
            ds = pydicom.dcmread(f)
            ds.SeriesInstanceUID = series
            ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID = generate_uid()
            group.append(ds)
        out.append(group)
    return out


def _run(datasets: list[list], track: bool, out: Path) -> tuple[list[float], dict]:
    from pynetdicom import AE
    from pynetdicom.sop_class import MRImageStorage

    from zframe.scanner import NodeConfig, StorageSCP
    from zframe.scanner.dimse_routing import route_by_kind
    from zframe.scanner.tracks import TrackConfig

    node = StorageSCP(NodeConfig(out_dir=out, idle_s=30.0, report=False, track=TrackConfig() if track else None),
                      host="127.0.0.1", port=0)
    node.start()
    times = []
    try:
        ae = AE(ae_title="SCANNER")
        ae.add_requested_context(MRImageStorage)
        assoc = ae.associate("127.0.0.1", node.address[1], ae_title="ZFRAME")
        assert assoc.is_established
        route_by_kind(assoc)
        try:
            for group in datasets:
                for ds in group:
                    t0 = time.perf_counter()
                    status = assoc.send_c_store(ds)
                    times.append(1e3 * (time.perf_counter() - t0))
                    assert int(status.Status) == 0
        finally:
            assoc.release()
        counts = {}
        if node.tracks is not None:
            end = time.monotonic() + 120
            while node.tracks.waiting() and time.monotonic() < end:
                time.sleep(0.05)
            t = node.tracks
            counts = {"queued": t.queued, "tracked": t.tracked, "dropped": t.dropped, "updates": t.updates}
    finally:
        node.stop()
    return times, counts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--copies", type=int, default=4)
    args = ap.parse_args(argv)
    logging.getLogger("zframe.scanner").setLevel(logging.CRITICAL)
    logging.getLogger("pynetdicom").setLevel(logging.CRITICAL)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        data = _series(root, args.copies)
        rt = {False: [], True: []}
        counts = []
        for r in range(args.runs):
            for track in (False, True):
                times, c = _run(data, track, root / f"out-{r}-{int(track)}")
                rt[track] += times
                if track:
                    counts.append(c)
    print(f"load: {os.getloadavg()[0]:.1f} {os.getloadavg()[1]:.1f} {os.getloadavg()[2]:.1f}; "
          f"{args.runs} run(s) x {args.copies} series x 11 instances back to back, per mode")
    for track in (False, True):
        a = np.array(rt[track])
        print(f"  {'--track' if track else 'no track':>8}: C-STORE round trip median {np.median(a):.1f} ms, "
              f"p95 {np.percentile(a, 95):.1f} ms, max {a.max():.1f} ms (n = {a.size})")
    a, b = np.array(rt[False]), np.array(rt[True])
    print(f"  ratio --track / no track: median {np.median(b) / np.median(a):.2f}, p95 "
          f"{np.percentile(b, 95) / np.percentile(a, 95):.2f}")
    for c in counts:
        print(f"  tracker: {c}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
