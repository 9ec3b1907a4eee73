"""Each DIMSE message of an association to the thread that waits for it.

pynetdicom (3.0) hands every decoded DIMSE message to one queue that two threads read:
the association's reactor (``get_msg(block=False)`` each loop; it serves *requests*
and drops anything else with "Received unexpected ... service message") and a
``send_*()`` call (``get_msg(block=True)``, waiting for its *response*). ``send_*()``
pauses the reactor first, but its pause check reads a flag the reactor set *before*
passing its checkpoint, so a reactor thread descheduled there (a loaded CPU) wakes
after the request went out, takes the response off the queue and drops it. The
sender then waits its DIMSE timeout for a response that was delivered, and aborts
the association (or the peer aborts it first, at its network timeout). The same
race, the other way round, hands a request that arrives during a ``send_*()`` to that
call as if it were its response, and the request is never answered.

:func:`route_by_kind` gives each kind of message to its own reader: the reactor
takes only requests, a ``send_*()`` call only responses (and pynetdicom's ``(None,
None)`` wake-up at abort or close). Neither then can take what the other waits for,
whatever the threads' timing. A response that nothing waits for (no request of this
side is unanswered) is still the reactor's, which drops it as before: a peer cannot
pile messages up in the queue. For associations whose ``send_*()`` calls wait for one
response per request: every ``send_*()`` of this node (N-EVENT-REPORT) and of a
storage SCU (C-STORE, C-ECHO, N-ACTION); not a C-FIND, C-GET or C-MOVE SCU.
"""

from __future__ import annotations

import time

__all__ = ["route_by_kind"]


def _is_request(item) -> bool:
    msg = item[1]
    if msg is None:
        return False
    valid = getattr(msg, "is_valid_request", None)  # (pynetdicom 2.1+; else its class names end _RQ)
    return bool(valid) if valid is not None else type(msg).__name__.endswith("_RQ")


def _routable(dimse) -> bool:
    """Does this pynetdicom's DIMSE provider have the parts :func:`route_by_kind` uses
    (a ``queue.Queue`` as ``msg_queue``, ``get_msg``, ``send_msg``, ``dimse_timeout``)?"""
    q = getattr(dimse, "msg_queue", None)
    return (q is not None and all(hasattr(q, a) for a in ("queue", "mutex", "not_empty", "not_full"))
            and callable(getattr(dimse, "get_msg", None)) and callable(getattr(dimse, "send_msg", None))
            and hasattr(dimse, "dimse_timeout"))


def route_by_kind(assoc) -> bool:
    """Make ``assoc``'s DIMSE queue give requests to its reactor and responses to its
    ``send_*()`` calls (see the module doc). Call once the association is established
    (pynetdicom's ``EVT_ACCEPTED`` on the acceptor, after ``AE.associate`` on the
    requestor); calling it again does nothing more. Returns False, changing nothing,
    when this pynetdicom's DIMSE provider is not built as this expects (its race then
    stays: the caller logs it)."""
    dimse = getattr(assoc, "dimse", None)
    if getattr(dimse, "_zframe_routed", False):
        return True
    if not _routable(dimse):
        return False
    q = dimse.msg_queue
    awaited = [0]  # requests this side sent whose response is not taken yet (under q.mutex)
    send = dimse.send_msg

    def send_msg(primitive, context_id: int) -> None:
        if primitive.MessageIDBeingRespondedTo is None:  # a request (pynetdicom's own test)
            with q.mutex:
                awaited[0] += 1
        send(primitive, context_id)

    def get_msg(block: bool = False):
        # block=False: the reactor, which serves requests; block=True: a send_*() call,
        # which waits up to the DIMSE timeout for its response.
        timeout = dimse.dimse_timeout
        end = None if timeout is None else time.monotonic() + timeout
        with q.not_empty:
            while True:
                for i, item in enumerate(q.queue):
                    if _is_request(item) != block or (not block and awaited[0] == 0):
                        del q.queue[i]
                        q.not_full.notify()
                        break
                else:
                    item = None
                    left = None if end is None else end - time.monotonic()
                    if block and (left is None or left > 0):
                        q.not_empty.wait(left)
                        continue
                if block:  # this send_*() call waits no more, answered or not
                    awaited[0] = max(0, awaited[0] - 1)
                return item if item is not None else (None, None)

    dimse.send_msg = send_msg
    dimse.get_msg = get_msg
    dimse._zframe_routed = True
    return True
