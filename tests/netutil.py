"""Loopback helpers shared by the network tests (DICOM node, PACS, OpenIGTLink, tracking)."""

from __future__ import annotations

import socket
import time


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bound and released by the OS)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, what: str, timeout: float, poll_s: float = 0.02):
    """Poll ``predicate()`` until it returns something truthy (returned) or ``timeout`` seconds pass.

    Raises ``AssertionError`` naming ``what`` on timeout, so a hung server fails its test
    instead of the suite.
    """
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
