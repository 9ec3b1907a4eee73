"""At the scanner: a DICOM node (``zframe listen``) and a folder watcher
(``zframe watch``) that localize each Z-frame series as it arrives and hand the pose to
the robot over OpenIGTLink.

Data flow, one way: instances in (:mod:`.scp`: C-STORE, written atomically before they
are acknowledged; :mod:`.watch`: files in an export folder) -> series bookkeeping and
completion by idle time (:class:`~.pipeline.SeriesTracker`) -> localization off the
network thread and results written atomically (:class:`~.pipeline.Localizer`) -> pose
to OpenIGTLink (:class:`zframe.igtl.IgtlLink`, optional acknowledgement).
:mod:`.store` makes names from UIDs safe and keeps every write inside the output
folder; :mod:`.service` runs a node until SIGTERM/SIGINT.
"""

from .pipeline import DEFAULT_IDLE_S, NodeConfig, SeriesOutcome, SeriesTracker
from .scp import DEFAULT_AE_TITLE, DEFAULT_PORT, StorageSCP
from .service import run_until_signal
from .store import safe_name
from .watch import DEFAULT_OUT_NAME, FolderWatcher

__all__ = [
    "DEFAULT_AE_TITLE",
    "DEFAULT_IDLE_S",
    "DEFAULT_OUT_NAME",
    "DEFAULT_PORT",
    "FolderWatcher",
    "NodeConfig",
    "SeriesOutcome",
    "SeriesTracker",
    "StorageSCP",
    "run_until_signal",
    "safe_name",
]
