"""Render ``report.html`` in a real headless browser and check it: every image loaded, nothing wider than the page.

    python -m bess_dist_ctrl.analysis.browser_check out/report/report.html [--screenshot PNG] [--browser chromium]

``make report-check`` runs it (and installs Debian's ``chromium`` first if it is missing). Two browser runs:

1. a copy of the page with a small probe script added (the report itself has no script) is loaded with
   ``--dump-dom``; at the ``load`` event the probe counts the images that loaded and decoded (``complete``
   and ``naturalWidth > 0``, and decoded to its last row), and measures the document and every table against
   the window width, and writes its findings into the DOM, which the browser prints;
2. the report itself is rendered to a full-page PNG (``--screenshot``), as tall as the probe measured it.

Exit status 0 if every image loaded and nothing overflows the window, else 1 (2 if the browser is missing or
fails); one JSON line with the findings goes to stdout.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

WINDOW_WIDTH = 1280  # px: a laptop browser window
PROBE_HEIGHT = 1000  # px: the window of the probe run (the page scrolls; widths are what it checks)
MAX_SCREENSHOT_HEIGHT = 30000  # px: beyond this Chromium's capture is unreliable
BROWSER_TIMEOUT_S = 120.0
PROBE_ID = "bess-report-check"
BROWSER_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--hide-scrollbars",
                 "--no-first-run", "--no-default-browser-check", "--disable-extensions", "--mute-audio")

# Runs at the load event (every image fetched and decoded or failed by then): an image that failed to decode is
# ``complete`` with ``naturalWidth`` 0; one that decoded only in part (a truncated or corrupt PNG) is drawn with
# its missing rows transparent, so the last row of every image is drawn to a canvas and must be opaque (the
# report's figures have an opaque background).
PROBE = """<script>
window.addEventListener("load", () => {
  const imgs = Array.from(document.images);
  const whole = (img) => {  // the last pixel row drawn opaque: the figures have an opaque background
    const c = document.createElement("canvas");
    c.width = img.naturalWidth; c.height = img.naturalHeight;
    const g = c.getContext("2d");
    g.drawImage(img, 0, 0);
    const row = g.getImageData(0, img.naturalHeight - 1, img.naturalWidth, 1).data;
    for (let i = 3; i < row.length; i += 4) { if (row[i] === 0) return false; }
    return true;
  };
  const ok = imgs.map((img) => img.complete && img.naturalWidth > 0 && img.naturalHeight > 0 && whole(img));
  const doc = document.documentElement;
  const tables = Array.from(document.querySelectorAll("table")).map((t) => ({
    width: Math.ceil(t.getBoundingClientRect().right), scroll: t.scrollWidth, client: t.clientWidth}));
  const out = {images: imgs.length, loaded: ok.filter(Boolean).length,
    failed: imgs.map((img, i) => ok[i] ? null : img.alt).filter((a) => a !== null),
    image_sizes: imgs.map((img) => [img.naturalWidth, img.naturalHeight]),
    window_width: window.innerWidth, page_width: doc.scrollWidth, page_height: doc.scrollHeight,
    widest_table: Math.max(0, ...tables.map((t) => t.width)),
    tables_overflowing: tables.filter((t) => t.scroll > t.client + 1 || t.width > window.innerWidth).length};
  const pre = document.createElement("pre");
  pre.id = "PROBE_ID";
  pre.textContent = JSON.stringify(out);
  document.body.appendChild(pre);
});
</script>""".replace("PROBE_ID", PROBE_ID)


@dataclass
class BrowserCheck:
    """What the browser found in the page."""

    report: str
    browser: str
    images: int
    loaded: int
    failed: list[str]
    window_width: int
    page_width: int
    page_height: int
    widest_table: int
    tables_overflowing: int
    screenshot: str | None = None
    screenshot_size: tuple[int, int] | None = None

    @property
    def ok(self) -> bool:
        """Every image loaded and decoded, and neither the page nor a table is wider than the window."""
        return (self.images > 0 and self.loaded == self.images and not self.failed
                and self.page_width <= self.window_width and self.tables_overflowing == 0
                and (self.screenshot is None or self.screenshot_size is not None))


class BrowserError(RuntimeError):
    """The browser is missing, failed, or printed no findings."""


def find_browser(name: str | None = None) -> str:
    """The path of a Chromium executable (``name``, else ``chromium`` or ``chromium-browser`` on PATH)."""
    for candidate in ([name] if name else ["chromium", "chromium-browser", "google-chrome"]):
        path = shutil.which(candidate)
        if path:
            return path
    raise BrowserError(f"no browser {name or 'chromium'} on PATH (make report-check installs Debian's chromium)")


def _run(browser: str, args: Sequence[str], profile: Path) -> str:
    cmd = [browser, *BROWSER_FLAGS, f"--user-data-dir={profile}", *args]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=BROWSER_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        raise BrowserError(f"{browser} did not finish within {BROWSER_TIMEOUT_S:g} s") from None
    if done.returncode != 0:
        tail = (done.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise BrowserError(f"{browser} exited with {done.returncode}: {tail}")
    return done.stdout


def probe(report: Path, browser: str, workdir: Path, width: int = WINDOW_WIDTH) -> dict:
    """Load a copy of ``report`` with the probe script in the browser; return the probe's findings."""
    page = report.read_text()
    if "</body>" not in page:
        raise BrowserError(f"{report}: no </body> in the page")
    copy = workdir / "probe.html"
    copy.write_text(page.replace("</body>", PROBE + "</body>", 1))
    dom = _run(browser, [f"--window-size={width},{PROBE_HEIGHT}", "--virtual-time-budget=20000",
                         "--run-all-compositor-stages-before-draw", "--dump-dom", copy.as_uri()],
               workdir / "profile-probe")
    start = dom.find(f'<pre id="{PROBE_ID}">')
    if start < 0:
        raise BrowserError(f"{browser} rendered {report} but the probe reported nothing (the load event never came)")
    text = dom[start:].split(">", 1)[1].split("</pre>", 1)[0]
    return json.loads(text.replace("&quot;", '"').replace("&lt;", "<").replace("&gt;", ">").replace("&amp;", "&"))


def screenshot(report: Path, browser: str, png: Path, height: int, workdir: Path, width: int = WINDOW_WIDTH
               ) -> tuple[int, int]:
    """Render ``report`` itself to ``png`` as one full-page image; return its size in pixels."""
    from PIL import Image

    png.parent.mkdir(parents=True, exist_ok=True)
    png.unlink(missing_ok=True)
    height = max(PROBE_HEIGHT, min(height, MAX_SCREENSHOT_HEIGHT))
    _run(browser, [f"--window-size={width},{height}", "--virtual-time-budget=20000",
                   f"--screenshot={png}", report.resolve().as_uri()], workdir / "profile-shot")
    if not png.is_file():
        raise BrowserError(f"{browser} wrote no screenshot {png}")
    with Image.open(png) as img:
        img.load()
        return img.size


def check(report: Path, shot: Path | None, browser_name: str | None = None, width: int = WINDOW_WIDTH
          ) -> BrowserCheck:
    """Probe ``report`` in a ``width`` px wide browser window and (if ``shot``) save its screenshot; return the
    findings."""
    browser = find_browser(browser_name)
    with tempfile.TemporaryDirectory(prefix="report-check-") as tmp:
        found = probe(report, browser, Path(tmp), width)
        result = BrowserCheck(str(report), browser, int(found["images"]), int(found["loaded"]), list(found["failed"]),
                              int(found["window_width"]), int(found["page_width"]), int(found["page_height"]),
                              int(found["widest_table"]), int(found["tables_overflowing"]))
        if shot is not None:
            result.screenshot = str(shot)
            result.screenshot_size = screenshot(report, browser, shot, result.page_height, Path(tmp), width)
    return result


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: check one report, print the findings as JSON, exit 0 only if the page passed."""
    parser = argparse.ArgumentParser(prog="python -m bess_dist_ctrl.analysis.browser_check",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("report", type=Path, help="the report.html to render")
    parser.add_argument("--screenshot", type=Path, default=None,
                        help="where to save a full-page PNG of the rendered report (default: none)")
    parser.add_argument("--browser", default=None, help="browser executable (default: chromium on PATH)")
    parser.add_argument("--window-width", type=int, default=WINDOW_WIDTH,
                        help=f"width of the browser window in px, which nothing may exceed (default {WINDOW_WIDTH})")
    args = parser.parse_args(argv)
    if not args.report.is_file():
        print(f"error: {args.report}: no such report (make demo writes out/report/report.html)", file=sys.stderr)
        return 2
    try:
        result = check(args.report, args.screenshot, args.browser, args.window_width)
    except BrowserError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(json.dumps({**asdict(result), "ok": result.ok}))
    if not result.ok:
        print(f"error: {args.report}: {result.loaded} of {result.images} images loaded"
              f"{' (failed: ' + ', '.join(result.failed) + ')' if result.failed else ''}; page {result.page_width} px "
              f"wide in a {result.window_width} px window, {result.tables_overflowing} tables overflowing",
              file=sys.stderr)
        return 1
    print(f"{args.report}: all {result.images} images loaded, page fits {result.window_width} px"
          + (f"; screenshot {result.screenshot} ({result.screenshot_size[0]} x {result.screenshot_size[1]} px)"
             if result.screenshot and result.screenshot_size else ""), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
