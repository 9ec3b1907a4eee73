"""``zframe track``: follow the frame image by image, from a recorded series or live.

The parser is built here (imported by :mod:`zframe.cli`, argparse only); the handler
imports the tracker when it runs.

- ``zframe track SERIES --replay --out track.jsonl``: a DICOM series (repeated positions
  allowed) or a NIfTI time series, replayed in acquisition order (:mod:`.replay`);
- ``zframe track --igtl-listen PORT``: an OpenIGTLink server receiving IMAGE messages
  (:mod:`.igtl_server`), until SIGINT / SIGTERM (or ``--max-images``);
- outputs: ``--out`` (JSONL, one line per update), ``--igtl HOST:PORT`` (TRANSFORM and
  state stream, :mod:`.output`), ``--report`` (the HTML track report, :mod:`.report`).

Exit codes: 0 the frame was settled at least once and the stream ended without error;
1 the images were read but never gave a settled pose; 2 unusable input or arguments.
"""

from __future__ import annotations

import logging
import sys

__all__ = ["add_track_parser", "run_track"]

log = logging.getLogger("zframe.tracking")


def add_track_parser(sub, handler=None) -> None:
    """Add the ``track`` subcommand to ``sub`` (argparse subparsers); ``handler(args)``
    runs it (the CLI passes one that hands :func:`run_track` its output helpers)."""
    p = sub.add_parser(
        "track",
        help="track the frame as it moves: a pose from every image (a recorded series, or live over OpenIGTLink)",
        description="Follow the Z-frame image by image. --replay reads a DICOM series (repeated positions "
        "allowed) or a NIfTI time series in acquisition order (AcquisitionTime / ContentTime, then "
        "InstanceNumber); --igtl-listen PORT receives OpenIGTLink IMAGE messages. Each image gives an "
        "update: a state (acquiring, settled, moving, lost), the pose (frame -> LPS / RAS, mm) when there "
        "is one, its uncertainty and the images it rests on. Exit 0: settled at least once; 1: never "
        "settled; 2: unusable input or arguments.",
    )
    p.add_argument("input", metavar="SERIES", nargs="?",
                   help="with --replay: a DICOM folder or file, or a NIfTI (3D or 4D time series) file")
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--replay", action="store_true", help="replay SERIES image by image in acquisition order")
    mode.add_argument("--igtl-listen", type=int, metavar="PORT",
                      help="receive OpenIGTLink IMAGE messages on PORT (0: any free port, logged)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address --igtl-listen binds (default 127.0.0.1: this machine only)")
    p.add_argument("--out", metavar="TRACK.jsonl", help="write one JSON line per update")
    p.add_argument("--report", metavar="TRACK.html", help="write the track report (pose vs time, states)")
    p.add_argument("--igtl", metavar="HOST:PORT", help="send poses (TRANSFORM frame_to_ras) and the state "
                   "(STRING <name>State) to an OpenIGTLink receiver")
    p.add_argument("--igtl-name", default="ZFrameToScanner", help="TRANSFORM device name (default ZFrameToScanner)")
    p.add_argument("--igtl-every", action="store_true",
                   help="send a TRANSFORM for every update with a pose (default: settled poses only)")
    p.add_argument("--frame", default="z001", metavar="NAME", help="frame model: a shipped name or a JSON file")
    p.add_argument("--centre-method", default="flip", choices=["flip", "centroid"], help="blob centre method")
    from ..choices import DIRECTIONS  # (no heavy import: --help stays fast)

    p.add_argument("--z-toward", default="S", type=str.upper, choices=DIRECTIONS, metavar="{L,R,A,P,S,I}",
                   help="patient direction frame +z points toward (default S)")
    p.add_argument("--x-toward", default=None, type=str.upper, choices=DIRECTIONS, metavar="{L,R,A,P,S,I}",
                   help="patient direction frame +x points toward (optional)")
    p.add_argument("--series", metavar="UID", help="SeriesInstanceUID when the folder holds several series")
    p.add_argument("--nifti-transform", choices=["sform", "qform"],
                   help="with --replay of a NIfTI whose sform and qform disagree: the one that holds the scanner "
                   "geometry (default: refuse such a file)")
    p.add_argument("--slice-thickness", type=float, metavar="MM",
                   help="slice thickness of received images, mm (default: the IMAGE k spacing)")
    p.add_argument("--queue", type=int, default=32, metavar="N",
                   help="received images waiting at most (the oldest is dropped beyond; default 32)")
    p.add_argument("--max-images", type=int, metavar="N", help="stop after N images")
    when = p.add_mutually_exclusive_group()
    when.add_argument("--refit-first", dest="answer_first", action="store_false",
                      help="every update waits for all of localize's stages on the window with its image "
                      "(default: a still image of a settled window is answered once the window with it is "
                      "refitted from the pose and split-tested, and localize's later checks run after the "
                      "update went out; JSON 'pose_from' and 'pending' say so)")
    when.add_argument("--answer-first", dest="answer_first", action="store_true",
                      help="the default (see --refit-first)")
    p.set_defaults(answer_first=True)
    p.add_argument("--force", action="store_true", help="replace existing output files")
    p.set_defaults(func=handler or run_track)


def _check_args(args, check_outputs) -> None:
    from ..errors import InputError

    if args.replay and not args.input:
        raise InputError("--replay needs the SERIES to replay")
    if args.igtl_listen is not None and args.input:
        raise InputError("--igtl-listen receives its images over the network: give no SERIES (or use --replay)")
    if args.max_images is not None and args.max_images < 1:
        raise InputError(f"--max-images must be at least 1, got {args.max_images}")
    if args.queue < 1:
        raise InputError(f"--queue must be at least 1, got {args.queue}")
    if args.slice_thickness is not None:
        from ..volume import spacing_problem

        problem = spacing_problem(args.slice_thickness)
        if problem is not None:
            raise InputError(f"--slice-thickness {args.slice_thickness:g}: {problem}")
    if args.igtl:  # a receiver that cannot be reached is an argument error now, not a failure per pose
        from ..igtl import resolve_network_target

        resolve_network_target(args.igtl, "--igtl")
    if check_outputs is not None:
        check_outputs(args, flags=("out", "report"))


class _Sinks:
    """Every output of one run; each update goes to all of them."""

    def __init__(self, args):
        from .output import JsonlWriter, PoseStream

        self.jsonl = JsonlWriter(args.out, force=args.force) if args.out else None
        self.stream = None
        if args.igtl:
            from ..igtl import parse_host_port

            host, port = parse_host_port(args.igtl)  # (resolved at start: _check_args)
            self.stream = PoseStream(host, port, args.igtl_name, every=args.igtl_every)
        self.updates = []
        self.delivery_ms = []

    def emit(self, update, extra: dict | None = None, received_at: float | None = None) -> None:
        """Send (first: the receiver is waiting), then record. ``received_at``: when the
        image's last byte arrived (``time.perf_counter()``), for the delivery time."""
        import time

        extra = dict(extra or {})
        if self.stream is not None:
            self.stream.send(update)
        if received_at is not None:
            extra["delivery_ms"] = round(1e3 * (time.perf_counter() - received_at), 3)
            self.delivery_ms.append(extra["delivery_ms"])
        if self.jsonl is not None:
            self.jsonl.write(update, extra)
        self.updates.append(update)

    def close(self) -> None:
        if self.jsonl is not None:
            self.jsonl.close()
        if self.stream is not None:
            self.stream.close()


def _tracker(args):
    from .tracker import Tracker, TrackParams

    return Tracker(args.frame, centre_method=args.centre_method, z_toward=args.z_toward, x_toward=args.x_toward,
                   params=TrackParams(defer_refit=bool(getattr(args, "answer_first", True))))


def run_track(args, check_outputs=None, emit=print, wrote=None) -> int:
    """Run ``zframe track`` (module docstring). ``check_outputs(args, flags)`` refuses
    outputs that cannot be written (the CLI's own check), ``emit(text)`` prints a line,
    ``wrote(path, what)`` says which file was written."""
    from ..errors import InputError

    _emit = emit
    _wrote = wrote or (lambda path, what: emit(f"  wrote {path} ({what})"))
    _check_args(args, check_outputs)
    _log_to_stderr(getattr(args, "verbose", False))
    tracker = _tracker(args)
    replay = None
    if args.replay:  # the headers are checked before any output is opened (or replaced)
        from .replay import replay_images

        import itertools

        warnings: list = []
        images = iter(replay_images(args.input, series=args.series, warnings=warnings,
                                    nifti_transform=getattr(args, "nifti_transform", None)))
        first = next(images, None)  # (a single file's pixels, an unreadable first volume: refused here)
        if first is None:
            raise InputError(f"{args.input}: no image could be replayed" + "".join(f"; {w}" for w in warnings[:3]))
        replay = (itertools.chain([first], images), warnings)
    server = None
    if not args.replay:  # the port is taken before any output is opened (or replaced)
        from .igtl_server import ImageServer

        server = ImageServer(args.igtl_listen, host=args.host, queue_size=args.queue,
                             slice_thickness_mm=args.slice_thickness).start()
    try:
        sinks = _Sinks(args)
    except BaseException:
        if server is not None:
            server.stop()
        raise
    try:
        if args.replay:
            n = _replay(args, tracker, sinks, *replay)
        else:
            n = _listen(args, tracker, sinks, server)
    finally:
        sinks.close()
    ups = sinks.updates
    counts = {s: sum(u.state == s for u in ups) for s in ("acquiring", "settled", "moving", "lost")}
    moves = sum(1 for a, b in zip(ups, ups[1:]) if b.state == "moving" and a.state != "moving")
    _emit(f"zframe track: {n} image(s), {len(ups)} update(s): " + ", ".join(f"{v} {k}" for k, v in counts.items())
          + f"; {moves} move(s) noticed")
    last = next((u for u in reversed(ups) if u.ok), None)
    if last is not None:
        t = last.frame_to_lps.translation
        _emit(f"  last settled pose (image {last.index}): frame -> LPS translation ({t[0]:.3f}, {t[1]:.3f}, "
              f"{t[2]:.3f}) mm" + ("" if last.uncertainty is None else
                                   f", TRE 95% {last.uncertainty.tre_95_mm:.2f} mm at the target"))
    if ups:
        _emit(f"  final state: {ups[-1].state} ({ups[-1].reason})")
    if sinks.jsonl is not None:
        _wrote(sinks.jsonl.path, f"{sinks.jsonl.lines} updates, one JSON object per line")
    if args.report:
        from ..io import write_output
        from .report import track_report

        html = track_report(ups, title=f"zframe track: {args.input or 'OpenIGTLink :%s' % args.igtl_listen}",
                            command_line=getattr(args, "command_line", ""), frame=tracker.frame_model)
        _wrote(write_output(args.report, html, force=args.force), "the track report")
    if sinks.stream is not None:
        _emit(f"  sent {sinks.stream.sent} update(s) to {sinks.stream.where} ({sinks.stream.failed} failed)")
    if not ups:
        if args.replay:
            raise InputError(f"{args.input}: no image could be tracked")
        _emit("  no image was received")
        return 1
    return 0 if last is not None else 1


def _log_to_stderr(verbose: bool) -> None:
    lg = logging.getLogger("zframe.tracking")
    if not any(getattr(h, "_zframe_track", False) for h in lg.handlers):
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(logging.Formatter("%(asctime)s zframe track %(levelname)s: %(message)s"))
        h._zframe_track = True
        lg.addHandler(h)
    lg.setLevel(logging.DEBUG if verbose else logging.INFO)
    lg.propagate = False


def _replay(args, tracker, sinks, images, warnings) -> int:
    from ..errors import InputError

    n = 0
    for im in images:
        for w in warnings:
            log.warning("%s", w)
        warnings.clear()
        try:
            up = tracker.update(im.pixels, im.geometry, im.time_s)
        except InputError as exc:
            log.warning("%s: %s", im.source, exc)
            continue
        sinks.emit(up, {"source": im.source})
        tracker.refit()  # (a still image answered before the window's refit with it: the refit now, as live)
        n += 1
        if args.max_images is not None and n >= args.max_images:
            break
    for w in warnings:
        log.warning("%s", w)
    return n


def _listen(args, tracker, sinks, server) -> int:
    import signal
    import threading

    from ..errors import InputError

    stop = threading.Event()

    def on_signal(signum, frame):  # noqa: ARG001
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    n = 0
    try:
        with server:  # (started by run_track; stopped on the way out)
            log.info("tracking images received on %s:%d (Ctrl-C to stop)", args.host, server.port)
            while not stop.is_set():
                item = server.get(timeout_s=0.2)
                if item is None:
                    continue
                try:
                    up = tracker.update(item.pixels, item.geometries, item.time_s)
                except InputError as exc:
                    log.warning("IMAGE '%s' #%d from %s: %s", item.device, item.sequence, item.peer, exc)
                    continue
                sinks.emit(up, {"device": item.device, "message": item.sequence}, received_at=item.received_at)
                n += 1
                log.info("image %d: %s%s (%.1f ms to track, %.1f ms from receipt to sent)", up.index, up.state,
                         "" if up.frame_to_lps is None else " pose", up.latency_ms, sinks.delivery_ms[-1])
                if not server.waiting:  # the answer is out: the window's refit with it while the link is idle
                    tracker.refit()  # (else the next update runs it first, on its own clock)
                if args.max_images is not None and n >= args.max_images:
                    break
            if server.dropped:
                log.warning("%d image(s) were dropped because the tracker was behind", server.dropped)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return n
