"""Screenshot an output folder's report.html in headless Chromium, offline, to look at it.

    python pipelines/screenshot_report.py OUT/report.html [-o shot.png] [--height 5000]

Uses the OS's Chromium (Debian: ``apt-get install -y chromium``) with every network feature
off and a fresh profile, so the picture shows what a pilot sees with no connection: a report
that needed a CDN would come out with empty charts. The window is as tall as ``--height``
(Chromium's --screenshot takes the window, not the whole page; a URL #fragment to scroll to a
section gave a blank picture). Exit status 2 when no Chromium is installed.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
# Network, sync and update features off: nothing may reach out, nothing waits on a timeout.
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--hide-scrollbars", "--disable-extensions", "--mute-audio")


def find_browser() -> str | None:
    """Path of an installed Chromium, or None."""
    return next((p for p in map(shutil.which, BROWSERS) if p), None)


def screenshot(html: str | Path, png: str | Path, width: int = 1280, height: int = 5000,
               timeout: float = 120.0) -> Path:
    """Render ``html`` in headless Chromium and write a ``width`` x ``height`` PNG."""
    browser = find_browser()
    if browser is None:
        raise FileNotFoundError("no Chromium found (apt-get install -y chromium)")
    html, png = Path(html).resolve(), Path(png).resolve()
    if not html.is_file():
        raise FileNotFoundError(f"{html} does not exist")
    png.parent.mkdir(parents=True, exist_ok=True)
    png.unlink(missing_ok=True)
    url = html.as_uri()
    with tempfile.TemporaryDirectory(prefix="drkf-chromium-") as profile:
        cmd = [browser, *FLAGS, f"--user-data-dir={profile}", f"--window-size={width},{height}",
               # let the viewer's script run before the picture is taken
               "--virtual-time-budget=10000", f"--screenshot={png}", url]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if not png.is_file():
        raise RuntimeError(f"Chromium wrote no screenshot (exit {proc.returncode}):\n"
                           + proc.stderr[-2000:])
    return png


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("html", type=Path, help="report.html (or any page)")
    ap.add_argument("-o", "--output", type=Path, default=None,
                    help="PNG to write (default: beside the page, <name>.png)")
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=5000)
    args = ap.parse_args(argv)
    if find_browser() is None:
        print("screenshot_report: no Chromium installed (apt-get install -y chromium)",
              file=sys.stderr)
        return 2
    out = args.output or args.html.with_suffix(".png")
    print(screenshot(args.html, out, args.width, args.height))
    return 0


if __name__ == "__main__":
    sys.exit(main())
