"""How fast the tracker turns an image into a pose (issue 22's speed targets).

1. **One update** (slice in, pose out, 256 x 256, the `paper` scan's 7-slice slab
   scanned repeatedly, frame still, window full): median and 99th percentile of
   ``Tracker.update`` wall time, and where the time goes (detection, the move test,
   the window's refit by stage), against the targets median <= 5 ms, p99 <= 15 ms.
2. **IGTL IMAGE in to TRANSFORM out** over loopback: a sender thread sends one IMAGE
   message at a time (the next one after the TRANSFORM of the last arrived, so nothing
   queues), the :class:`~zframe.tracking.igtl_server.ImageServer` receives it, the
   tracker updates, :class:`~zframe.tracking.output.PoseStream` sends the TRANSFORM
   (``--igtl-every``) to a receiver thread; the time from just before the IMAGE is
   sent to the TRANSFORM's last byte read, p50 / p95, against the target p95 <= 20 ms.

Wall-clock figures on a shared machine are noisy: each figure is printed with the load
average beside it; the update loop is repeated (``--repeat``) and the per-image minimum
over repeats is reported too (the least disturbed run).

    python benchmarks/bench_tracking.py [--images 42] [--repeat 3] [--messages 40]
"""

from __future__ import annotations

import argparse
import os
import socket
import struct
import threading
import time
from collections import Counter

import numpy as np


def _load() -> str:
    try:
        return "load average %.2f %.2f %.2f" % os.getloadavg()
    except OSError:
        return "load average unknown"


def _images(n: int, seed: int = 1):
    from zframe.phantom.trajectory import render_trajectory

    return render_trajectory("paper", [{"kind": "still", "images": n}], seed=seed)


def _geo(v):
    from zframe.tracking import SliceGeometry

    return SliceGeometry(v.origins_lps[0], v.row_dir, v.col_dir, v.pixel_spacing_mm, v.slice_thickness_mm)


def bench_updates(tp, repeat: int) -> dict:
    from zframe.tracking import Tracker

    warm = 7  # the first pass fills the window (and the first image is found from scratch)
    runs, parts, cpu = [], [], []
    routes = Counter()
    for _ in range(repeat):
        tr = Tracker("z001")
        times, breakdown = [], []
        for i, (im, t) in enumerate(zip(tp.images, tp.times_s)):
            c0 = time.process_time()
            up = tr.update(im.volume.voxels[0], _geo(im.volume), float(t))
            c1 = time.process_time()
            if i >= warm:
                times.append(up.latency_ms)
                breakdown.append(up.timings_ms)
                cpu.append(1e3 * (c1 - c0))
            assert i < warm or up.state == "settled", (i, up.state, up.reason)
        runs.append(times)
        parts.extend(breakdown)
        routes.update(tr.route_counts)
    arr = np.array(runs)  # (repeat, images)
    best = arr.min(axis=0)
    keys = sorted({k for b in parts for k in b})
    share = {k: float(np.median([b.get(k, 0.0) for b in parts])) for k in keys}
    return {"all": arr.ravel(), "best": best, "parts": share, "cpu": np.array(cpu), "routes": routes}


def cpu_by_stage(tp, n: int = 30) -> dict:
    """CPU time (ms, ``time.process_time``, per call: median and minimum of ``n`` calls)
    of each stage of one settled update, on a full window, as the tracker runs them:
    less disturbed by the machine's load than the wall times. Also the whole pipeline
    on the window (the route when the warm one is closed), not part of the sum."""
    from zframe.localization import localize_detections
    from zframe.plane import SliceStack
    from zframe.tracking import Tracker, motion, stages

    tr = Tracker("z001")
    for i, (im, t) in enumerate(zip(tp.images[:8], tp.times_s[:8])):
        tr.update(im.volume.voxels[0], _geo(im.volume), float(t))
    fit, e = tr._fit, tr._window[-1]
    obs, _, assignment = tr._label(e, fit.pose)
    kept = fit.observations.select(fit.inliers)
    group = tr._image_of[fit.observations.slice_index[fit.inliers]]
    vol, ordered, raw = tr._volume()
    known = fit.labels_by_image({w.image.index: w.detections for w in tr._window})
    labels = {k: known[im.index] for k, im in enumerate(ordered)}
    stack = SliceStack.from_volume(vol)
    start, why = stages.warm_start(stack, raw, labels, fit.pose, tr.settings)
    assert start is not None, why
    request = stages._request(vol, tr.settings)

    def cpu(fn, reps=n):
        ts = []
        for _ in range(reps):
            t = time.process_time()
            fn()
            ts.append(time.process_time() - t)
        return 1e3 * float(np.median(ts)), 1e3 * float(np.min(ts))

    parts = {
        "detect the new image (detection.detect_slice)": cpu(
            lambda: stages.detect(e.image.pixels, e.image.geometry.pixel_spacing_mm, tr.settings)),
        "label it by the pose (matching.label_by_pose)": cpu(lambda: tr._label(e, fit.pose)),
        "move tests, alone and with the image before (tracking.motion)": tuple(2 * v for v in cpu(
            lambda: motion.test_move(tr.frame_model, fit.pose, fit.uncertainty, obs))),
        "the window as a volume (tracking.images.window_volume)": cpu(tr._volume),
        "warm start: refit from the pose, relabel, checks (stages.warm_start)": cpu(
            lambda: stages.warm_start(stack, raw, labels, fit.pose, tr.settings)),
        "localize's stages after refine (hypotheses, consistency, uncertainty, judge)": cpu(
            lambda: localize_detections(stack, raw, tr.frame_model, request, tr.settings.params, start=start)),
        "window split test (tracking.motion.test_split)": cpu(
            lambda: motion.test_split(tr.frame_model, fit.pose, kept, group)),
    }
    full = cpu(lambda: stages.refine(vol, raw, fit.pose, tr.settings), max(n // 3, 3))
    return parts, full


class _Receiver(threading.Thread):
    """A bare OpenIGTLink receiver: reads messages, timestamps each TRANSFORM's arrival."""

    def __init__(self):
        super().__init__(daemon=True)
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.arrivals: dict[int, float] = {}
        self.cond = threading.Condition()

    def run(self):
        conn, _ = self.sock.accept()
        buf = b""
        while True:
            chunk = conn.recv(1 << 16)
            if not chunk:
                return
            buf += chunk
            while len(buf) >= 58:
                mtype = buf[2:14].rstrip(b"\0").decode()
                size = struct.unpack("> Q", buf[42:50])[0]
                if len(buf) < 58 + size:
                    break
                body, buf = buf[58:58 + size], buf[58 + size:]
                if mtype == "TRANSFORM":
                    now = time.perf_counter()
                    idx = _meta_index(body)
                    with self.cond:
                        self.arrivals[idx] = now
                        self.cond.notify_all()

    def wait(self, idx: int, timeout: float = 30.0) -> float | None:
        end = time.monotonic() + timeout
        with self.cond:
            while idx not in self.arrivals:
                left = end - time.monotonic()
                if left <= 0:
                    return None
                self.cond.wait(left)
            return self.arrivals[idx]


def _meta_index(body: bytes) -> int:
    ext, mh, mb, _ = struct.unpack("> H H I I", body[:12])
    meta = body[len(body) - (mh + mb):]
    count = struct.unpack("> H", meta[:2])[0]
    pos = 2 + 8 * count
    for i in range(count):
        kl, _enc, vl = struct.unpack("> H H I", meta[2 + 8 * i:10 + 8 * i])
        key = meta[pos:pos + kl].decode()
        pos += kl
        val = meta[pos:pos + vl].decode()
        pos += vl
        if key == "ZFrameIndex":
            return int(val)
    return -1


def bench_igtl(tp, n_messages: int) -> dict:
    import pyigtl

    from zframe.tracking import Tracker
    from zframe.tracking.igtl_server import ImageServer
    from zframe.tracking.output import PoseStream

    recv = _Receiver()
    recv.start()
    stream = PoseStream("127.0.0.1", recv.port, every=True)
    tracker = Tracker("z001")
    sent_at: dict[int, float] = {}
    marks: dict[int, list] = {}  # image -> [received, tracked, sent] perf_counter times
    stop = threading.Event()
    with ImageServer(0, queue_size=4) as server:
        def worker():
            while not stop.is_set():
                item = server.get(0.1)
                if item is None:
                    continue
                up = tracker.update(item.pixels, item.geometries, item.time_s)
                mark = marks[up.index] = [item.received_at, time.perf_counter(), None]
                stream.send(up)
                mark[2] = time.perf_counter()

        th = threading.Thread(target=worker, daemon=True)
        th.start()
        sock = socket.create_connection(("127.0.0.1", server.port))
        lat, parts = [], []
        for i in range(n_messages):
            im = tp.images[i % len(tp.images)].volume
            m = _geo(im).ijk_to_lps()
            msg = pyigtl.ImageMessage(im.voxels[0][None].astype(np.float32), ijk_to_world_matrix=m,
                                      world_coordinate_system="lps", timestamp=1000.0 + i, device_name="Image")
            payload = msg.pack()
            t0 = time.perf_counter()
            sock.sendall(payload)
            sent_at[i] = t0
            got = recv.wait(i)
            if got is None:
                raise RuntimeError(f"no TRANSFORM for image {i}")
            if i >= 7:
                lat.append(1e3 * (got - t0))
                while marks.get(i, [0, 0, None])[2] is None:  # the worker notes its send after it
                    time.sleep(0.0005)
                rcv, trk, snt = marks[i]
                parts.append((rcv - t0, trk - rcv, snt - trk, got - snt))
        sock.close()
        stop.set()
        th.join(2)
    stream.close()
    parts = 1e3 * np.array(parts)
    return {"latency": np.array(lat), "dropped": server.dropped, "parts": np.median(parts, axis=0)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=int, default=42, help="images per run (the first 7 fill the window)")
    ap.add_argument("--repeat", type=int, default=3, help="runs of the update loop")
    ap.add_argument("--messages", type=int, default=40, help="IMAGE messages over loopback")
    args = ap.parse_args(argv)
    tp = _images(args.images)
    print(f"zframe tracking speed: 256x256 paper slices, 7-slice slab scanned repeatedly, frame still ({_load()})")
    r = bench_updates(tp, args.repeat)
    med, p99 = float(np.median(r["all"])), float(np.percentile(r["all"], 99))
    bmed, bp99 = float(np.median(r["best"])), float(np.percentile(r["best"], 99))
    print(f"  one update (slice in, pose out), {r['all'].size} updates: median {med:.1f} ms, p99 {p99:.1f} ms; "
          f"best of {args.repeat} per image: median {bmed:.1f} ms, p99 {bp99:.1f} ms")
    print(f"    against the targets: median {bmed / 5.0:.1f}x the 5 ms target, p99 {bp99 / 15.0:.1f}x the 15 ms target")
    cmed, cp99 = float(np.median(r["cpu"])), float(np.percentile(r["cpu"], 99))
    print(f"    CPU time of this process per update (less sensitive to the load): median {cmed:.1f} ms, p99 {cp99:.1f} ms "
          f"({cmed / 5.0:.1f}x / {cp99 / 15.0:.1f}x the targets)")
    parts = r["parts"]
    total = parts.get("detect", 0) + parts.get("track", 0)
    print(f"    how the still images' windows were refitted: {dict(r['routes'])}")
    print("    where the time goes (median ms per update, wall):")
    for k in ("detect", "track", "warm", "warm start", "refine", "match", "solve", "hypotheses", "consistency",
              "uncertainty", "judge"):
        if k in parts:
            print(f"      {k:12s} {parts[k]:7.2f} ms  ({100 * parts[k] / max(total, 1e-9):4.0f} % of the update)")
    print("      (track = move tests + window refit + split test; warm = the refit by the warm route: warm start "
          "(refit from the pose, relabel, checks), then localize's stages after refine: hypotheses, consistency "
          "(motion test), uncertainty, judge; refine / match / solve: the whole pipeline, where it ran)")
    print(f"  ({_load()})")
    parts, full = cpu_by_stage(tp)
    total = sum(v[0] for v in parts.values())
    total_min = sum(v[1] for v in parts.values())
    print(f"  CPU time per stage of one settled update (ms per call, median and minimum of 30; {_load()}):")
    for k, (med_k, min_k) in parts.items():
        print(f"      {med_k:7.2f} {min_k:7.2f} ms  ({100 * med_k / total:4.0f} %)  {k}")
    print(f"      {total:7.2f} {total_min:7.2f} ms  in all ({total / 5.0:.1f}x / {total_min / 5.0:.1f}x the 5 ms "
          "median target)")
    print(f"      {full[0]:7.2f} {full[1]:7.2f} ms  (not in the sum) the whole pipeline on the window, the route "
          "when the warm one is closed (localize_detections with the ranking)")
    g = bench_igtl(tp, args.messages)
    lat = g["latency"]
    p50, p95 = float(np.median(lat)), float(np.percentile(lat, 95))
    print(f"  IGTL IMAGE in -> TRANSFORM out over loopback, {lat.size} messages: median {p50:.1f} ms, p95 {p95:.1f} ms "
          f"({p95 / 20.0:.1f}x the 20 ms p95 target); {g['dropped']} dropped")
    a, b, c, _ = g["parts"]
    print(f"    where the time goes (median ms): IMAGE sent -> received, checked and decoded {a:.1f}; tracker update "
          f"{b:.1f}; TRANSFORM and state STRING packed and sent {c:.1f} (the receiver reads the TRANSFORM meanwhile)")
    print(f"  ({_load()})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
