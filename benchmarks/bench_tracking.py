"""How fast the tracker turns an image into a pose (issue 22's speed targets).

1. **One update** (slice in, pose out, 256 x 256, the `paper` scan's 7-slice slab
   scanned repeatedly, frame still, window full): median and 99th percentile of
   ``Tracker.update`` wall time and CPU, and where the time goes (detection, the move
   test, the window's refit by stage), against the targets median <= 5 ms, p99 <= 15 ms;
   in both modes, runs alternated: the answer first (the default,
   ``TrackParams(defer_refit=True)``: a still image of a settled window answered once it
   passed the move tests and the window with it was refitted from the pose and
   split-tested; localize's later stages on it run after, ``Tracker.refit``, timed apart)
   and the refit first (``TrackParams(defer_refit=False)``, ``zframe track --refit-first``).
2. **IGTL IMAGE in to TRANSFORM out** over loopback, as deployed, in both modes
   (the default or ``--refit-first``), back to back and at a scanner's pace (``--intervals``): a pyigtl
   ``OpenIGTLinkClient`` sends one IMAGE message at a time (the next one after the
   TRANSFORM of the last arrived, so nothing queues) to ``zframe track --igtl-listen``
   (a subprocess, ``--igtl-every``), a pyigtl ``OpenIGTLinkServer`` receives the
   TRANSFORMs; the time from pyigtl's ``send_message`` to the TRANSFORM unpacked, p50 /
   p95 / p99, against the target p95 <= 20 ms, with the update and receipt-to-sent times
   from the run's JSONL, the server's own CPU per message, and how long after its
   TRANSFORM the state STRING arrives.
3. **Where the CPU goes** by zframe module and function (cProfile).

Wall-clock figures on a shared machine are noisy: each figure is printed with the load
average beside it; the update loop is repeated (``--repeat``) and the per-image minimum
over repeats is reported too (the least disturbed run).

    python benchmarks/bench_tracking.py [--images 42] [--repeat 3] [--messages 40] [--igtl-runs 1]
        [--intervals 0,0.1]
"""

from __future__ import annotations

import argparse
import os
import socket
import threading
import time
from collections import Counter

import numpy as np


def _cpu_ms(fn, reps: int) -> tuple[float, float]:
    """CPU time of ``fn()`` (ms, this process): median and minimum of ``reps`` calls."""
    ts = []
    for _ in range(reps):
        t = time.process_time()
        fn()
        ts.append(time.process_time() - t)
    return 1e3 * float(np.median(ts)), 1e3 * float(np.min(ts))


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


MODES = {"answer first": True, "refit first": False}  # TrackParams.defer_refit


def bench_updates(tp, repeat: int, margin: float | None = None) -> dict:
    """Per mode (``MODES``: a still image of a settled window answered before the
    window's refit with it, then :meth:`Tracker.refit` as ``zframe track`` runs it after
    sending; or the refit before the answer, as before), runs alternated so that both
    see the same machine: wall time and CPU of each ``update`` (slice in, pose out) and
    CPU of each deferred refit."""
    from zframe.tracking import Tracker, TrackParams

    warm = 7  # the first pass fills the window (and the first image is found from scratch)
    out = {m: {"runs": [], "parts": [], "cpu": [], "refit_cpu": [], "pending": 0, "routes": Counter()} for m in MODES}
    for _ in range(repeat):
        for mode, defer in MODES.items():
            r = out[mode]
            tp_ = TrackParams(defer_refit=defer)
            tr = Tracker("z001", params=tp_ if margin is None or not defer else
                         TrackParams(defer_refit=True, defer_split_margin=margin))
            times = []
            for i, (im, t) in enumerate(zip(tp.images, tp.times_s)):
                c0 = time.process_time()
                up = tr.update(im.volume.voxels[0], _geo(im.volume), float(t))
                c1 = time.process_time()
                tr.refit()  # (nothing when the update refitted first)
                c2 = time.process_time()
                if i >= warm:
                    times.append(up.latency_ms)
                    r["parts"].append(up.timings_ms)
                    r["cpu"].append(1e3 * (c1 - c0))
                    if up.pending:
                        r["pending"] += 1
                        r["refit_cpu"].append(1e3 * (c2 - c1))
                assert i < warm or up.state == "settled", (i, up.state, up.reason)
            r["runs"].append(times)
            r["routes"].update(tr.route_counts)
    for r in out.values():
        arr = np.array(r["runs"])  # (repeat, images)
        keys = sorted({k for b in r["parts"] for k in b})
        r.update({"all": arr.ravel(), "best": arr.min(axis=0), "cpu": np.array(r["cpu"]),
                  "refit_cpu": np.array(r["refit_cpu"]),
                  "parts": {k: float(np.median([b.get(k, 0.0) for b in r["parts"]])) for k in keys}})
    return out


def answer_cpu(tp, n: int = 30) -> tuple[float, float]:
    """CPU (ms, median and minimum of ``n``) of an answer before the trust stages, on a
    full settled window: ``Tracker.update`` on a copy of the tracker each time, the
    refit after it not run."""
    import copy

    from zframe.tracking import Tracker, TrackParams

    tr = Tracker("z001", params=TrackParams(defer_refit=True))
    for im, t in zip(tp.images[:8], tp.times_s[:8]):
        tr.update(im.volume.voxels[0], _geo(im.volume), float(t))
        tr.refit()
    nxt = tp.images[8].volume

    def one_answer():
        c = copy.deepcopy(tr)
        t = time.process_time()
        up = c.update(nxt.voxels[0], _geo(nxt), 100.0)
        dt = time.process_time() - t
        assert up.pending, up.reason
        return dt

    answers = [one_answer() for _ in range(n)]
    return 1e3 * float(np.median(answers)), 1e3 * float(np.min(answers))


#: The stages of ``cpu_by_stage`` an answer before the trust stages runs (the others run after it).
ANSWER_STAGES = ("detect", "label", "move tests", "the window", "warm start", "window split")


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
        tr.refit()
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
    request = stages._request(vol.n_slices, tr.settings)

    def cpu(fn, reps=n):
        return _cpu_ms(fn, reps)

    parts = {
        "detect the new image (detection.detect_slice)": cpu(
            lambda: stages.detect(e.image.pixels, e.image.geometry.pixel_spacing_mm, tr.settings)),
        "label it by the pose (matching.label_by_pose)": cpu(lambda: tr._label(e, fit.pose)),
        "move tests, alone and with the image before (tracking.motion)": tuple(2 * v for v in cpu(
            lambda: motion.test_move(tr.frame_model, fit.pose, fit.uncertainty, obs))),
        "the window with it as a volume (tracking.images.window_volume)": cpu(tr._volume),
        "warm start: refit from the pose, relabel, checks (stages.warm_start)": cpu(
            lambda: stages.warm_start(stack, raw, labels, fit.pose, tr.settings)),
        "localize's stages after refine (hypotheses, consistency, uncertainty, judge)": cpu(
            lambda: localize_detections(stack, raw, tr.frame_model, request, tr.settings.params, start=start)),
        "window split test in time (tracking.motion.test_split)": cpu(
            lambda: motion.test_split(tr.frame_model, fit.pose, kept, group)),
    }
    full = cpu(lambda: stages.refine(vol, raw, fit.pose, tr.settings), max(n // 3, 3))
    return parts, full


def cpu_by_module(tp, n_updates: int = 28) -> tuple[dict, dict]:
    """Where the CPU of the settled updates goes, by zframe module: ``cProfile`` over
    ``n_updates`` settled updates, each function's own time given to the zframe module
    that spent it, time inside numpy / OpenCV / builtins given to the zframe functions
    that called them (in proportion to the time of each call edge, up the callers until
    a zframe function). Shares of the profiled total (the profiler's overhead inflates
    small Python calls, so shares, not milliseconds)."""
    import cProfile
    import pstats

    from zframe.tracking import Tracker

    tr = Tracker("z001")
    ims = list(zip(tp.images, tp.times_s))
    for im, t in ims[:7]:
        tr.update(im.volume.voxels[0], _geo(im.volume), float(t))
        tr.refit()
    prof = cProfile.Profile()
    prof.enable()
    for im, t in ims[7:7 + n_updates]:  # (the answer and the deferred refit: all the CPU of an image)
        tr.update(im.volume.voxels[0], _geo(im.volume), float(t))
        tr.refit()
    prof.disable()
    stats = pstats.Stats(prof).stats  # func -> (cc, nc, tt, ct, callers{func: (cc, nc, tt, ct)})

    def module(func):
        path = func[0].replace(os.sep, "/")
        if "/zframe/" not in path or "site-packages" in path:
            return None
        return "zframe." + path.rsplit("/zframe/", 1)[1][:-3].replace("/", ".")

    shares: Counter = Counter()
    funcs: Counter = Counter()

    def give(func, amount, depth=0):
        mod = module(func)
        if mod is not None:
            shares[mod] += amount
            funcs[f"{mod}.{func[2]}"] += amount
            return
        callers = stats.get(func, (0, 0, 0, 0, {}))[4]
        total = sum(edge[3] for edge in callers.values())
        if depth > 30 or not callers or total <= 0:
            shares["(outside zframe, caller unknown)"] += amount
            return
        for caller, edge in callers.items():
            give(caller, amount * edge[3] / total, depth + 1)

    for func, (_cc, _nc, tt, _ct, _callers) in stats.items():
        if tt > 0:
            give(func, tt)
    whole = sum(shares.values())
    return ({k: v / whole for k, v in shares.most_common()}, {k: v / whole for k, v in funcs.most_common(12)})


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _timed_receiver(port: int):
    """A pyigtl ``OpenIGTLinkServer`` (3D Slicer's role) that notes when each TRANSFORM
    arrives (``time.perf_counter()`` as pyigtl's thread has unpacked it), by its
    ``ZFrameIndex`` metadata."""
    import signal

    import pyigtl

    class Timed(pyigtl.OpenIGTLinkServer):
        def __init__(self, *a, **kw):
            self.arrivals: dict[int, float] = {}
            self.states: dict[int, float] = {}
            self.cond = threading.Condition()
            super().__init__(*a, **kw)

        def _receive_message_from_socket(self, ssocket):
            got = super()._receive_message_from_socket(ssocket)
            if got:
                now = time.perf_counter()
                with self.lock_incoming_messages:
                    tf = self.incoming_messages.pop("ZFrameToScanner", None)
                    st = self.incoming_messages.pop("ZFrameToScannerState", None)
                with self.cond:
                    if tf is not None:
                        self.arrivals[int(tf.metadata.get("ZFrameIndex", -1))] = now
                    if st is not None:  # "<state> index=<i> ...": after every update, pose or not
                        self.states[int(st.string.split("index=")[1].split()[0])] = now
                    self.cond.notify_all()
            return got

        def wait(self, idx: int, timeout: float = 60.0) -> float | None:
            """When the TRANSFORM of image ``idx`` arrived (None: its update had no pose
            to send, or nothing within ``timeout``)."""
            end = time.monotonic() + timeout
            with self.cond:
                while idx not in self.states:
                    left = end - time.monotonic()
                    if left <= 0:
                        return None
                    self.cond.wait(left)
                return self.arrivals.get(idx)

    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    server = Timed(port=port, local_server=True)
    for s, h in old.items():  # (pyigtl's server takes over SIGINT / SIGTERM)
        signal.signal(s, h)
    return server


def igtl_cpu(tp, n: int = 30) -> dict:
    """CPU (ms per call, median of ``n``) of the server's own work per message: the
    IMAGE's CRC-64 check, its decoding (:func:`~zframe.tracking.igtl_server.decode_image`),
    and packing the TRANSFORM and state STRING (:class:`~zframe.tracking.output.PoseStream`)."""
    import pyigtl
    import pyigtl.messages as pm

    from zframe.tracking import Tracker
    from zframe.tracking.igtl_server import decode_image
    from zframe.tracking.output import PoseStream

    im = tp.images[0].volume
    msg = pyigtl.ImageMessage(im.voxels[0][None].astype(np.float32), ijk_to_world_matrix=_geo(im).ijk_to_lps(),
                              world_coordinate_system="lps", timestamp=1000.0, device_name="Image")
    body = msg.pack()[58:]
    tr = Tracker("z001")
    for k in range(3):
        v = tp.images[k].volume
        up = tr.update(v.voxels[0], _geo(v), float(k))
    stream = PoseStream("127.0.0.1", 9, every=True)  # (packing only: nothing is sent, no connection opened)

    def cpu(fn):
        return _cpu_ms(fn, n)[0]
    return {"CRC-64": cpu(lambda: pm.CRC64(body)), "decoding": cpu(lambda: decode_image({"version": 1}, body)),
            "packing": cpu(lambda: stream._payloads(up))}


def bench_igtl(tp, n_messages: int, refit_first: bool = False, interval_s: float = 0.0) -> dict:
    """IMAGE in -> TRANSFORM out end to end: a pyigtl ``OpenIGTLinkClient`` sends IMAGE
    messages to ``zframe track --igtl-listen`` (a subprocess, as deployed; ``--igtl-every``,
    ``--out`` JSONL), a pyigtl ``OpenIGTLinkServer`` receives the TRANSFORMs. One
    message at a time: the next is sent once the TRANSFORM of the last one arrived, so
    nothing queues. Latency: from the call of pyigtl's ``send_message`` to the TRANSFORM
    unpacked by the receiver. The JSONL says, per image, the tracker's update
    (``latency_ms``) and receipt of the IMAGE's last byte to the TRANSFORM written
    (``delivery_ms``); the rest is pyigtl's sender (it writes from a thread polling every
    10 ms), loopback and pyigtl's receiver. ``refit_first``: ``zframe track --refit-first``
    (every stage before each update goes out; False: the default, the answer first); ``interval_s``: the next IMAGE is
    sent that long after the last one was (at the earliest once its TRANSFORM arrived),
    a scanner's image rate; 0: at once (back to back: the next image then arrives while
    the last one's deferred refit runs, and waits for it)."""
    import json
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    import pyigtl

    p_in, p_out = _free_port(), _free_port()
    receiver = _timed_receiver(p_out)
    tmp = Path(tempfile.mkdtemp(prefix="zframe-bench-igtl-"))
    jsonl = tmp / "live.jsonl"
    proc = subprocess.Popen([sys.executable, "-m", "zframe.cli", "track", "--igtl-listen", str(p_in), "--igtl",
                             f"127.0.0.1:{p_out}", "--igtl-every", "--out", str(jsonl), "--max-images",
                             str(n_messages)] + (["--refit-first"] if refit_first else []),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            cwd=tmp)  # (not the checkout: ``-m`` would import zframe from the working directory)
    sender = None
    lat, gap = {}, {}
    try:
        deadline = time.monotonic() + 120
        while True:  # wait for the listener
            try:
                socket.create_connection(("127.0.0.1", p_in), timeout=0.5).close()
                break
            except OSError:
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise RuntimeError("zframe track --igtl-listen did not start") from None
                time.sleep(0.1)
        sender = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=p_in)
        for i in range(n_messages):
            im = tp.images[i % len(tp.images)].volume
            msg = pyigtl.ImageMessage(im.voxels[0][None].astype(np.float32), ijk_to_world_matrix=_geo(im).ijk_to_lps(),
                                      world_coordinate_system="lps", timestamp=1000.0 + i, device_name="Image")
            if i and interval_s > 0:
                time.sleep(max(0.0, t0 + interval_s - time.perf_counter()))
            t0 = time.perf_counter()
            sender.send_message(msg, wait=False)
            got = receiver.wait(i)
            if got is not None:
                lat[i] = 1e3 * (got - t0)
                gap[i] = 1e3 * (receiver.states[i] - got)
        proc.communicate(timeout=120)
    finally:
        if sender is not None:
            sender.stop()
        if proc.poll() is None:
            proc.kill()
        receiver.stop()
    lines = [json.loads(x) for x in jsonl.read_text().splitlines()]
    keep = [x for x in lines if x["index"] >= 7 and x["index"] in lat]  # the first pass fills the window
    return {"latency": np.array([lat[x["index"]] for x in keep]), "pending": sum(bool(x["pending"]) for x in keep),
            "update": np.array([x["latency_ms"] for x in keep]),
            "delivery": np.array([x["delivery_ms"] for x in keep]),
            "states": Counter(x["state"] for x in keep),
            "string_after_ms": np.array([gap[x["index"]] for x in keep])}


def stream_cpu(seeds: int) -> dict:
    """CPU of every update of moving streams (the bench study ``tracking``'s 0.5 mm and
    0.5 deg steps on ``paper``, seeds ``1..seeds``), the default tracker, bucketed by
    what the update had to run: an answer before the trust stages; a settled update that
    ran every stage first (the window young after a move, the warm start closed, the
    split test near a move); a ``moving`` update (a move noticed: the window restarts
    and its pose is found from the images after the move); the others (the first
    images, acquiring). Says where the tail of the update times comes from."""
    from zframe.bench.studies.tracking import TRAJECTORIES
    from zframe.phantom.trajectory import render_trajectory
    from zframe.tracking import Tracker

    out: dict = {"answered early": [], "settled, every stage first": [], "moving": [], "acquiring / lost": []}
    refits, why = [], Counter()
    for name in ("step 0.5 mm along L", "step 0.5 deg about L"):
        for seed in range(1, seeds + 1):
            tp = render_trajectory("paper", TRAJECTORIES[name], seed=seed)
            tr = Tracker("z001")
            for im, t in zip(tp.images, tp.times_s):
                before = Counter(tr.route_counts)
                c0 = time.process_time()
                up = tr.update(im.volume.voxels[0], _geo(im.volume), float(t))
                c1 = time.process_time()
                tr.refit()
                c2 = time.process_time()
                kind = ("answered early" if up.pending else "settled, every stage first" if up.state == "settled"
                        else "moving" if up.state == "moving" else "acquiring / lost")
                out[kind].append(1e3 * (c1 - c0))
                if up.pending:
                    refits.append(1e3 * (c2 - c1))
                elif up.state == "settled":
                    routes = tr.route_counts - before
                    why[next(iter(routes)) if routes else "whole pipeline (after a move or a find)"] += 1
    out = {k: np.array(v) for k, v in out.items()}
    return {"kinds": out, "refits": np.array(refits), "why": why,
            "all": np.concatenate([v for v in out.values() if v.size])}


def _pct(a, q):
    return float(np.percentile(a, q)) if len(a) else float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=int, default=42, help="images per run (the first 7 fill the window)")
    ap.add_argument("--repeat", type=int, default=3, help="runs of the update loop per mode (alternated)")
    ap.add_argument("--messages", type=int, default=40, help="IMAGE messages over loopback per IGTL run")
    ap.add_argument("--igtl-runs", type=int, default=1, help="IGTL runs per mode and interval (alternated)")
    ap.add_argument("--split-margin", type=float, default=None,
                    help="TrackParams.defer_split_margin of the answer first's update loop (default: the default's)")
    ap.add_argument("--stream-seeds", type=int, default=4, help="seeds of the moving streams (stream_cpu)")
    ap.add_argument("--igtl-only", action="store_true",
                    help="only the IGTL end-to-end part (a short run while the machine is quiet)")
    ap.add_argument("--intervals", default="0,0.1",
                    help="seconds between IMAGE messages, comma-separated (0: back to back; default 0,0.1)")
    args = ap.parse_args(argv)
    tp = _images(args.images)
    print(f"zframe tracking speed: 256x256 paper slices, 7-slice slab scanned repeatedly, frame still ({_load()})")
    print("  modes: 'answer first' (the default) = a still image of a settled window is answered once it passed "
          "the move tests and the window with it was refitted from the pose and split-tested (the pose: that fit, "
          "with this image); localize's later stages on it (hypotheses, consistency, uncertainty, judge) run after, "
          "Tracker.refit, as zframe track runs them once the answer is sent; 'refit first' = "
          "TrackParams(defer_refit=False), every stage before the update returns. Runs alternated.")
    res = {} if args.igtl_only else bench_updates(tp, args.repeat, args.split_margin)
    for mode, r in res.items():
        med, p99 = float(np.median(r["all"])), _pct(r["all"], 99)
        cmed, cp99 = float(np.median(r["cpu"])), _pct(r["cpu"], 99)
        print(f"  {mode}: one update (slice in, pose out), {r['all'].size} updates ({r['pending']} answered before "
              f"their refit): wall median {med:.1f} ms, p99 {p99:.1f} ms; CPU median {cmed:.1f} ms, p99 {cp99:.1f} ms "
              f"({cmed / 5.0:.2f}x the 5 ms median target, {cp99 / 15.0:.2f}x the 15 ms p99 target)")
        if len(r["refit_cpu"]):
            rc = r["refit_cpu"]
            print(f"    the deferred refit, after the answer: CPU median {np.median(rc):.1f} ms, p99 {_pct(rc, 99):.1f} ms;"
                  f" answer + refit {np.median(r['cpu']) + np.median(rc):.1f} ms per image (median + median)")
        print(f"    how the still images' windows were refitted: {dict(r['routes'])}")
        parts = r["parts"]
        print("    median ms per update (wall, the update's own timings): " + ", ".join(
            f"{k} {v:.2f}" for k, v in parts.items() if k != "total"))
    if not args.igtl_only:
        _updates_by_stage(tp, res, args)
    _igtl(tp, args)
    return 0


def _updates_by_stage(tp, res, args) -> None:
    a, b = res["answer first"], res["refit first"]
    print(f"  answer first / refit first, CPU per update: median {np.median(a['cpu']) / np.median(b['cpu']):.2f}, "
          f"p99 {_pct(a['cpu'], 99) / _pct(b['cpu'], 99):.2f}; wall median "
          f"{np.median(a['all']) / np.median(b['all']):.2f} ({_load()})")
    st = stream_cpu(args.stream_seeds)
    n_all = st["all"].size
    print(f"  moving streams (steps of 0.5 mm and 0.5 deg, seeds 1-{args.stream_seeds}, the default tracker), CPU per "
          f"update: median {np.median(st['all']):.1f} ms, p95 {_pct(st['all'], 95):.1f}, p99 {_pct(st['all'], 99):.1f} "
          f"over {n_all} updates; by what the update ran ({_load()}):")
    for k, v in st["kinds"].items():
        if v.size:
            print(f"      {k}: {v.size} ({100 * v.size / n_all:.0f} %), median {np.median(v):.1f} ms, p99 "
                  f"{_pct(v, 99):.1f} ms")
    if st["refits"].size:
        print(f"      (the trust stages after an early answer: median {np.median(st['refits']):.1f} ms, p99 "
              f"{_pct(st['refits'], 99):.1f} ms)")
    print(f"      the settled updates that ran every stage first, by route: {dict(st['why'])}")
    whole = answer_cpu(tp)
    parts, full = cpu_by_stage(tp)
    total = sum(v[0] for v in parts.values())
    total_min = sum(v[1] for v in parts.values())
    print(f"  CPU time per stage of one settled image, the answer's and after it (ms per call, median and minimum "
          f"of 30; {_load()}):")
    for before in (True, False):
        keys = [k for k in parts if k.startswith(ANSWER_STAGES) == before]
        for k in keys:
            med_k, min_k = parts[k]
            print(f"      {med_k:7.2f} {min_k:7.2f} ms  ({100 * med_k / total:4.0f} %)  {k}")
        print(f"      {sum(parts[k][0] for k in keys):7.2f} {sum(parts[k][1] for k in keys):7.2f} ms  "
              + ("the answer's stages" if before else "after the answer (Tracker.refit)"))
    print(f"      {total:7.2f} {total_min:7.2f} ms  in all")
    print(f"      {whole[0]:7.2f} {whole[1]:7.2f} ms  an answer as a whole (Tracker.update on a settled window; the "
          "rest: the image's checks, the tracker's bookkeeping, the report)")
    print(f"      {full[0]:7.2f} {full[1]:7.2f} ms  (not in the sum) the whole pipeline on the window, the route "
          "when the warm one is closed (localize_detections with the ranking)")
    mods, funcs = cpu_by_module(tp)
    cmed = float(np.median(a["cpu"]) + np.median(a["refit_cpu"])) if len(a["refit_cpu"]) else float(np.median(a["cpu"]))
    print(f"  CPU of a settled image (answer and refit) by zframe module (cProfile over 28 images; numpy / OpenCV "
          f"time given to the zframe function that called it; share of the whole; {_load()}):")
    for k, v in mods.items():
        if v >= 0.01:
            print(f"      {100 * v:5.1f} %  ~{v * cmed:5.1f} ms  {k}")
    print(f"      (ms: the share times this run's median CPU per image, answer + refit, {cmed:.1f} ms)")
    print("    the functions that spend most of it (own time and the numpy / OpenCV time of their calls):")
    for k, v in funcs.items():
        print(f"      {100 * v:5.1f} %  {k}")


def _igtl(tp, args) -> None:
    intervals = [float(x) for x in args.intervals.split(",") if x.strip()]
    igtl = {}
    for _ in range(args.igtl_runs):
        for interval in intervals:
            for mode, defer in MODES.items():
                g = bench_igtl(tp, args.messages, refit_first=not defer, interval_s=interval)
                igtl.setdefault((interval, mode), []).append(g)
    for (interval, mode), gs in igtl.items():
        lat = np.concatenate([g["latency"] for g in gs])
        upd = np.concatenate([g["update"] for g in gs])
        dlv = np.concatenate([g["delivery"] for g in gs])
        gap = np.concatenate([g["string_after_ms"] for g in gs])
        p50, p95, p99 = (_pct(lat, q) for q in (50, 95, 99))
        states = sum((g["states"] for g in gs), Counter())
        when = "back to back" if interval == 0 else f"one every {1e3 * interval:.0f} ms"
        print(f"  IGTL IMAGE in -> TRANSFORM out, {mode}, {when} ({lat.size} messages, {dict(states)}, "
              f"{sum(g['pending'] for g in gs)} answered before their refit): p50 {p50:.1f} ms, p95 {p95:.1f} ms, "
              f"p99 {p99:.1f} ms ({p95 / 20.0:.2f}x the 20 ms p95 target)")
        print(f"    median ms: the tracker's update {np.median(upd):.1f} (p95 {_pct(upd, 95):.1f}); IMAGE received -> "
              f"TRANSFORM written {np.median(dlv):.1f} (the rest: decoding, the queue and sending "
              f"{np.median(dlv - upd):.1f}); pyigtl's sender, loopback and pyigtl's receiver "
              f"{float(np.median(lat - dlv)):.1f}; the state STRING {np.median(gap):.2f} after its TRANSFORM "
              f"(max {gap.max():.2f})")
    own = igtl_cpu(tp)
    print("  the server's own CPU per message (ms, median of 30): " + ", ".join(f"{k} {v:.2f}" for k, v in own.items())
          + f"; in all {sum(own.values()):.2f}")
    print(f"  ({_load()})")


if __name__ == "__main__":
    raise SystemExit(main())
