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
whatever the threads' timing. For associations whose ``send_*()`` calls wait only for
responses: every ``send_*()`` of this node (N-EVENT-REPORT) and of a storage SCU;
not a C-GET SCU, which receives C-STORE requests while it waits.
"""

from __future__ import annotations

import time

__all__ = ["route_by_kind"]


def _is_request(item) -> bool:
    msg = item[1]
    return msg is not None and bool(msg.is_valid_request)


def route_by_kind(assoc) -> None:
    """Make ``assoc``'s DIMSE queue give requests to its reactor and responses to its
    ``send_*()`` calls (see the module doc). Call once the association is established
    (pynetdicom's ``EVT_ACCEPTED`` on the acceptor, after ``AE.associate`` on the
    requestor); calling it again does nothing more."""
    dimse = assoc.dimse
    if getattr(dimse, "_zframe_routed", False):
        return
    q = dimse.msg_queue

    def get_msg(block: bool = False):
        # block=False: the reactor, which serves requests; block=True: a send_*() call,
        # which waits up to the DIMSE timeout for its response.
        timeout = dimse.dimse_timeout
        end = None if timeout is None else time.monotonic() + timeout
        with q.not_empty:
            while True:
                for i, item in enumerate(q.queue):
                    if _is_request(item) != block:
                        del q.queue[i]
                        q.not_full.notify()
                        return item
                if not block:
                    return None, None
                left = None if end is None else end - time.monotonic()
                if left is not None and left <= 0:
                    return None, None
                q.not_empty.wait(left)

    dimse.get_msg = get_msg
    dimse._zframe_routed = True
