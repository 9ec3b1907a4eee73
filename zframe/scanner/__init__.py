"""At the scanner: a DICOM node (``zframe listen``) and a folder watcher
(``zframe watch``) that localize each Z-frame series as it arrives and hand the pose to
the robot over OpenIGTLink.

Data flow, one way: instances in (:mod:`.scp`: C-STORE, written atomically before they
are acknowledged, behind :mod:`.server` (admission, timeouts, size bounds) and
:mod:`.access` (AE titles bound to hosts, TLS); :mod:`.watch`: files in an export
folder) -> series bookkeeping and completeness (:class:`~.pipeline.SeriesTracker`, the
network's evidence; :mod:`.completeness`, the headers' own) -> localization off the
network thread and results written atomically, one revision per change
(:class:`~.pipeline.Localizer`) -> a complete series' pose to OpenIGTLink
(:class:`zframe.igtl.IgtlLink`, optional acknowledgement) and its registration object
(:mod:`.archive`, ``--store-to``). :mod:`.dataset` decodes a
received data set within its bound; :mod:`.commitment` answers Storage Commitment;
:mod:`.dimse_routing` gives each DIMSE message to the thread that waits for it (requests to
pynetdicom's reactor, responses to a ``send_*()`` call);
:mod:`.store` makes names from UIDs safe and keeps every write inside the output
folder; :mod:`.logtext` escapes network text in log lines; :mod:`.service` runs a node
until SIGTERM/SIGINT.
"""

from .pipeline import DEFAULT_IDLE_S, NodeConfig, SeriesOutcome, SeriesTracker
from .scp import DEFAULT_AE_TITLE, DEFAULT_PORT, StorageSCP
from .server import DEFAULT_LIMITS, Limits
from .service import run_until_signal
from .store import safe_name
from .watch import DEFAULT_OUT_NAME, FolderWatcher

__all__ = [
    "DEFAULT_AE_TITLE",
    "DEFAULT_IDLE_S",
    "DEFAULT_LIMITS",
    "DEFAULT_OUT_NAME",
    "DEFAULT_PORT",
    "FolderWatcher",
    "Limits",
    "NodeConfig",
    "SeriesOutcome",
    "SeriesTracker",
    "StorageSCP",
    "run_until_signal",
    "safe_name",
]
