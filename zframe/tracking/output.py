"""Where the updates go: a JSONL record, and an OpenIGTLink TRANSFORM stream.

:class:`JsonlWriter` writes one JSON object per update (:meth:`TrackUpdate.to_dict`),
one line each, flushed as it comes, so the file can be followed while the scanner runs;
every line is complete JSON.

:class:`PoseStream` sends each update to an OpenIGTLink receiver (3D Slicer's
OpenIGTLinkIF, a robot controller) over one lasting connection
(:class:`zframe.igtl.IgtlLink`, which reconnects when the receiver restarts):

- a **TRANSFORM** ``<name>`` (default ``ZFrameToScanner``) holding ``frame_to_ras``
  (Slicer's convention), for settled poses (with ``every=True``, for every update that
  has a pose). It is an OpenIGTLink v3 message (header version 2) whose metadata say
  what the pose is worth: ``TransformStatus`` ``OK`` for a settled pose, ``INVALID``
  otherwise (the PLUS toolkit's key), ``ZFrameState``, ``ZFrameIndex``, ``ZFrameTimeS``,
  ``ZFrameTRE95mm`` and ``ZFramePoseFrom`` (``refit``, or ``warm refit, checks pending``:
  :attr:`zframe.tracking.TrackUpdate.pose_from`);
- a **STRING** ``<name>State`` (at most 20 characters: the name is shortened to fit)
  after every update, also when there is no pose to send (``moving`` without a pose,
  ``lost``): ``"<state> index=<i> time_s=<t> pose=<sent|none>"``, so a receiver that
  reads version-1 headers only still knows the state, and no receiver ever takes the
  last pose it got for the current one without being told otherwise.

The two leave together, in one write with Nagle's algorithm off (:meth:`IgtlLink.send
<zframe.igtl.IgtlLink.send>`): the STRING never waits behind the TRANSFORM's
acknowledgement.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import numpy as np

from ..errors import InputError

__all__ = ["JsonlWriter", "PoseStream", "state_name"]

log = logging.getLogger("zframe.tracking")


class JsonlWriter:
    """Append one JSON line per update to ``path`` (created; replaced only with ``force``)."""

    def __init__(self, path, force: bool = False):
        import json

        self._json = json
        self.path = Path(path)
        parent = self.path.parent if str(self.path.parent) else Path(".")
        if not parent.is_dir():
            raise InputError(f"{self.path}: folder {parent} does not exist; create it first")
        if self.path.is_dir():
            raise InputError(f"{self.path}: is a folder, not a file")
        if self.path.exists() and not force:
            raise InputError(f"{self.path}: already exists; use --force to replace it")
        self._fh = open(self.path, "w", encoding="utf-8")
        self.lines = 0

    def write(self, update, extra: dict | None = None) -> None:
        """One line: ``update.to_dict()`` with the keys of ``extra`` added."""
        record = update.to_dict()
        if extra:
            record.update(extra)
        self._fh.write(self._json.dumps(record, allow_nan=False) + "\n")
        self._fh.flush()
        self.lines += 1

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.flush()
            try:
                os.fsync(self._fh.fileno())
            except OSError:
                pass
            self._fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def state_name(name: str) -> str:
    """The STRING device name for the state of the TRANSFORM ``name`` (<= 20 bytes).

    >>> state_name("ZFrameToScanner"), state_name("AVeryLongDeviceName1")
    ('ZFrameToScannerState', 'AVeryLongDeviceState')
    """
    suffix = "State"
    return (name[: 20 - len(suffix)] + suffix) if len(name) + len(suffix) > 20 else name + suffix


class PoseStream:
    """Send updates as TRANSFORM (+ STRING state) messages (module docstring).

    Parameters
    ----------
    host, port : str, int
    name : str
        TRANSFORM device name (1-20 ASCII characters).
    every : bool
        Send a TRANSFORM for every update that has a pose (else settled poses only).
    timeout_s : float
    """

    def __init__(self, host: str, port: int, name: str = "ZFrameToScanner", every: bool = False,
                 timeout_s: float = 5.0):
        from ..igtl import IgtlLink, check_device_name

        self.name = check_device_name(name)
        self.state_device = state_name(name)
        self.every = bool(every)
        self.link = IgtlLink(host, port, timeout_s=timeout_s)
        self.sent = 0
        self.failed = 0
        self.where = f"{host}:{port}"

    def _payloads(self, update) -> list[bytes]:
        import pyigtl

        out = []
        pose = update.frame_to_ras
        send = pose is not None and (update.state == "settled" or self.every)
        if send:
            msg = pyigtl.TransformMessage(pose.matrix, timestamp=time.time(), device_name=self.name)
            msg.header_version = 2
            u = update.uncertainty
            msg.metadata = {"TransformStatus": "OK" if update.state == "settled" else "INVALID",
                            "ZFrameState": update.state, "ZFrameIndex": str(update.index),
                            "ZFrameTimeS": "" if update.time_s is None else f"{update.time_s:.6f}",
                            "ZFrameTRE95mm": "" if u is None else f"{float(u.tre_95_mm):.4f}",
                            "ZFramePoseFrom": update.pose_from or ""}
            out.append(msg.pack())
        t = "none" if update.time_s is None else f"{update.time_s:.6f}"
        text = f"{update.state} index={update.index} time_s={t} pose={'sent' if send else 'none'}"
        out.append(pyigtl.StringMessage(text, timestamp=time.time(), device_name=self.state_device).pack())
        return out

    def send(self, update) -> bool:
        """Send one update; a failure is logged and counted (the track goes on)."""
        try:
            self.link.send(*self._payloads(update))  # one write: the TRANSFORM (if any) and the state
            self.sent += 1
            return True
        except InputError as exc:
            self.failed += 1
            log.warning("image %d: pose not delivered to %s: %s", update.index, self.where, exc)
            return False

    def close(self) -> None:
        self.link.close()


def matrix_of(update) -> np.ndarray | None:
    """``frame_to_ras`` 4x4 of an update, or None."""
    return None if update.frame_to_ras is None else update.frame_to_ras.matrix
