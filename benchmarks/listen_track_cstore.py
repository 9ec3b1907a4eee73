"""The C-STORE round trip of ``zframe listen`` with and without ``--track``.

The node's C-STORE handler only queues a stored instance for the tracker (it never
waits for it): this measures that the round trip a sender sees (request sent ->
response received, pynetdicom's client over loopback) is the same with the tracker
running, also when instances come faster than it tracks them (back to back: the
tracker falls behind and drops the oldest waiting ones, counted).

Three modes: no ``--track``; ``--track``; and ``--track`` with the tracker held (its
worker blocked before its first instance, so it uses no CPU and every instance beyond
the queue is dropped): the handler's own cost (store, queue, answer) apart from the
tracker's CPU, which shares the node's process (and its GIL) with the network threads.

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


def _run(datasets: list[list], mode: str, out: Path) -> tuple[list[float], dict]:
    import threading

    from pynetdicom import AE
    from pynetdicom.sop_class import MRImageStorage

    from zframe.scanner import NodeConfig, StorageSCP
    from zframe.scanner.dimse_routing import route_by_kind
    from zframe.scanner.tracks import TrackConfig

    track = mode != "no track"
    node = StorageSCP(NodeConfig(out_dir=out, idle_s=30.0, report=False, track=TrackConfig() if track else None),
                      host="127.0.0.1", port=0)
    node.start()
    gate = threading.Event()
    if mode == "--track, tracker held":
        one = node.tracks._track
        node.tracks._track = lambda item: (gate.wait(), one(item))  # (this node's worker only)
    else:
        gate.set()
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
        gate.set()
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
        modes = ("no track", "--track", "--track, tracker held")
        rt = {m: [] for m in modes}
        counts = []
        for r in range(args.runs):
            for k, mode in enumerate(modes):
                times, c = _run(data, mode, root / f"out-{r}-{k}")
                rt[mode] += times
                if c:
                    counts.append((mode, c))
    print(f"load: {os.getloadavg()[0]:.1f} {os.getloadavg()[1]:.1f} {os.getloadavg()[2]:.1f}; "
          f"{args.runs} run(s) x {args.copies} series x 11 instances back to back, per mode")
    a = np.array(rt["no track"])
    for mode in modes:
        b = np.array(rt[mode])
        print(f"  {mode:>21}: C-STORE round trip median {np.median(b):.1f} ms, p95 {np.percentile(b, 95):.1f} ms, "
              f"max {b.max():.1f} ms (n = {b.size}); / no track: median {np.median(b) / np.median(a):.2f}, "
              f"p95 {np.percentile(b, 95) / np.percentile(a, 95):.2f}")
    for mode, c in counts:
        print(f"  tracker ({mode}): {c}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
