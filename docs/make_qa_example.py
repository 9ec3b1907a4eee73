"""Regenerate docs/qa_example.html (and docs/qa_example.png, if Chromium is installed)
from a real scan: the 3D Slicer ZFrameRegistration test volume CoverTemplateMasked.nrrd.

Usage (from the repository root)::

    python docs/make_qa_example.py [PATH/TO/CoverTemplateMasked.nrrd]

The default scan path is ``../shared/data/real/CoverTemplateMasked.nrrd`` next to the
repository. Runs the same code as ``zframe localize SCAN --report docs/qa_example.html``.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
DEFAULT_SCAN = REPO.parent / "shared" / "data" / "real" / "CoverTemplateMasked.nrrd"


def main(argv: list[str]) -> int:
    from zframe import io
    from zframe.localization import localize
    from zframe.qa import html_report

    scan = Path(argv[0]) if argv else DEFAULT_SCAN
    if not scan.exists():
        print(f"{scan}: not found; pass the path of CoverTemplateMasked.nrrd", file=sys.stderr)
        return 2
    volume = io.load(scan)
    loc = localize(volume)
    out = HERE / "qa_example.html"
    # a stable source label, independent of where the data sits on this machine
    io.write_output(out, html_report(volume, loc, source=f"shared/data/real/{scan.name}"), force=True)
    print(f"wrote {out} ({'OK' if loc.ok else 'FAILED'})")
    browser = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    if browser:
        png = HERE / "qa_example.png"
        with tempfile.TemporaryDirectory() as profile:
            subprocess.run(
                [browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run", "--hide-scrollbars",
                 f"--user-data-dir={profile}", f"--screenshot={png}", "--window-size=1200,2400",
                 out.as_uri()],
                check=False, capture_output=True, timeout=120,
            )
        if png.exists():
            print(f"wrote {png}")
    return 0 if loc.ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
