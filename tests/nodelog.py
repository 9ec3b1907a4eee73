"""The node's tests' shared parts (``test_scanner``, ``test_listen_track``): its log lines
recorded, and a node on a free loopback port (the fixtures ``node_log`` and ``make_node``)."""

from __future__ import annotations

import contextlib
import logging
import threading

import pytest

from netutil import wait_for


class NodeLog(logging.Handler):
    """Records the lines of one logger (``zframe.scanner``), whatever propagate says."""

    def __init__(self, wait_s: float):
        super().__init__(logging.DEBUG)
        self.lines: list[str] = []
        self._lock = threading.Lock()
        self._wait_s = wait_s

    def emit(self, record):
        with self._lock:
            self.lines.append(f"{record.levelname} {record.getMessage()}")

    def text(self) -> str:
        with self._lock:
            return "\n".join(self.lines)

    def wait_for(self, fragment: str, timeout: float | None = None) -> str:
        return wait_for(lambda: next((ln for ln in list(self.lines) if fragment in ln), None),
                        f"log line containing {fragment!r}", self._wait_s if timeout is None else timeout)


@contextlib.contextmanager
def node_log_of(name: str, wait_s: float):
    """A :class:`NodeLog` on logger ``name`` (level DEBUG) for the ``with`` block."""
    logger = logging.getLogger(name)
    handler = NodeLog(wait_s)
    old_level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.DEBUG)
    try:
        yield handler
    finally:
        logger.removeHandler(handler)
        logger.setLevel(old_level)


#: Seconds without a new instance after which a test node's series is due (short: tests
#: push whole series at once).
NODE_IDLE_S = 0.3
#: Generous waits: a loaded 2-core machine.
NODE_WAIT_S = 90.0


@pytest.fixture
def node_log():
    """The ``zframe.scanner`` log lines of the test."""
    with node_log_of("zframe.scanner", NODE_WAIT_S) as handler:
        yield handler


@pytest.fixture
def make_node(tmp_path, node_log):
    """Factory: a started StorageSCP on a free loopback port (``NodeConfig`` keywords:
    ``idle_s`` default :data:`NODE_IDLE_S`, no QA reports unless asked); stopped at teardown."""
    from zframe.scanner import Limits, NodeConfig, StorageSCP

    nodes = []

    def make(out=None, allow_ae=(), limits=None, tls=None, ae_title="ZFRAME", **config):
        config.setdefault("idle_s", NODE_IDLE_S)
        config.setdefault("report", False)  # QA reports are checked where they matter (1-2 s CPU each)
        scp = StorageSCP(NodeConfig(out_dir=out or tmp_path / "out", **config), host="127.0.0.1", port=0,
                         allow_ae=allow_ae, limits=limits or Limits(), ae_title=ae_title, **(tls or {}))
        scp.start()
        nodes.append(scp)
        return scp

    yield make
    for n in nodes:
        n.stop()
