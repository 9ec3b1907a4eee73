"""Regenerate docs/qa_example.html (and the screenshots docs/qa_example.png and
docs/qa_example_slices.png, if Chromium is installed)
from a real scan: the 3D Slicer ZFrameRegistration test volume CoverTemplateMasked.nrrd;
and docs/qa_z003.html / docs/qa_z003.png from the shared z003 scan next to it.

Usage (from the repository root)::

    python docs/make_qa_example.py [PATH/TO/CoverTemplateMasked.nrrd]

The default scan path is ``../shared/data/real/CoverTemplateMasked.nrrd`` next to the
repository. Runs the same code as ``zframe localize SCAN --report docs/qa_example.html``; the
screenshots are the first 2400 pixels of the page at 1280 pixels wide, and of its Slices
section alone (headless Chromium: ``apt-get install -y chromium``).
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
    label = f"shared/data/real/{scan.name}"
    command = f"zframe localize {label} --report docs/qa_example.html"
    io.write_output(out, html_report(volume, loc, source=label, command=command), force=True)
    print(f"wrote {out} ({'OK' if loc.ok else 'FAILED'})")
    browser = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    if browser:
        page = out.read_text(encoding="utf-8")
        with tempfile.TemporaryDirectory() as tmp:
            # the slices with their blob insets: the report's own Slices section, on its own page
            head, rest = page.split("<h2 id='slices'>", 1)
            slices = Path(tmp) / "slices.html"
            slices.write_text(head.split("<body>", 1)[0] + "<body><h2 id='slices'>" + rest.split("<h2>3D view", 1)[0]
                              + "</body></html>\n", encoding="utf-8")
            for png, url in ((HERE / "qa_example.png", out.as_uri()), (HERE / "qa_example_slices.png", slices.as_uri())):
                subprocess.run(
                    [browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                     "--disable-component-update", "--disable-sync", "--no-first-run", "--hide-scrollbars",
                     f"--user-data-dir={Path(tmp) / 'profile'}", f"--screenshot={png}", "--window-size=1280,2400",
                     url],
                    check=False, capture_output=True, timeout=120,
                )
                if png.exists():
                    print(f"wrote {png}")
    ok = loc.ok
    z003 = scan.parent / "BRP2021_2_AX_TSE_T2_COVER_TEMPLATE_z003.nrrd"
    if z003.exists():
        ok = _z003_example(z003, browser) and ok
    return 0 if ok else 1


def _z003_example(scan: Path, browser) -> bool:
    """docs/qa_z003.html and its screenshot docs/qa_z003.png: the nine-tube z003 frame."""
    from zframe import io
    from zframe.localization import localize
    from zframe.qa import html_report

    volume = io.load(scan)
    loc = localize(volume, frame="z003")
    out = HERE / "qa_z003.html"
    label = f"shared/data/real/{scan.name}"
    command = f"zframe localize {label} --frame z003 --report docs/qa_z003.html"
    io.write_output(out, html_report(volume, loc, source=label, command=command), force=True)
    print(f"wrote {out} ({'OK' if loc.ok else 'FAILED'})")
    if browser:
        with tempfile.TemporaryDirectory() as tmp:
            png = HERE / "qa_z003.png"
            subprocess.run(
                [browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run", "--hide-scrollbars",
                 f"--user-data-dir={Path(tmp) / 'profile'}", f"--screenshot={png}", "--window-size=1280,2400",
                 out.as_uri()],
                check=False, capture_output=True, timeout=120,
            )
            if png.exists():
                print(f"wrote {png}")
    return loc.ok


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
