"""bess_dist_ctrl.analysis.browser_check against a stand-in browser (``make report-check`` runs the real Chromium).

The stand-in is a script that answers ``--dump-dom`` with the DOM a browser would print after the probe ran
(findings given by the test) and ``--screenshot=PNG`` with a PNG, so the command's parsing, verdict and exit
status are checked without a browser on the machine.
"""

from __future__ import annotations

import json
import stat
import sys
from pathlib import Path

import pytest
from PIL import Image

from bess_dist_ctrl.analysis import browser_check

GOOD = {"images": 13, "loaded": 13, "failed": [], "window_width": 1280, "page_width": 1280, "page_height": 4000,
        "widest_table": 1190, "tables_overflowing": 0}


def fake_browser(tmp_path: Path, findings: dict | None) -> Path:
    """An executable that behaves like headless Chromium for the two runs browser_check makes."""
    script = tmp_path / "fake-chromium"
    dom = ("<html><body><p>page</p></body></html>" if findings is None else
           f'<html><body><pre id="{browser_check.PROBE_ID}">{json.dumps(findings).replace(chr(34), "&quot;")}'
           "</pre></body></html>")
    script.write_text(f"""#!{sys.executable}
import sys
args = sys.argv[1:]
assert "--headless" in args and "--no-sandbox" in args, args
page = args[-1]
assert page.startswith("file://"), page
shot = [a.split("=", 1)[1] for a in args if a.startswith("--screenshot=")]
if shot:
    from PIL import Image
    width, height = [int(v) for a in args if a.startswith("--window-size=") for v in a.split("=")[1].split(",")]
    Image.new("RGB", (width, height), "white").save(shot[0])
elif "--dump-dom" in args:
    assert "{browser_check.PROBE_ID}" in open(page[len("file://"):]).read()  # the probe went into the copy
    print({dom!r})
""")
    script.chmod(script.stat().st_mode | stat.S_IXUSR)
    return script


@pytest.fixture
def report(tmp_path: Path) -> Path:
    page = tmp_path / "report.html"
    page.write_text("<!DOCTYPE html><html><body><h1>r</h1></body></html>\n")
    return page


def test_a_page_whose_images_all_loaded_passes_and_the_screenshot_is_saved(tmp_path, report, capsys):
    shot = tmp_path / "shot.png"
    code = browser_check.main([str(report), "--screenshot", str(shot), "--browser", str(fake_browser(tmp_path, GOOD))])
    assert code == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["ok"] and printed["loaded"] == 13 and printed["screenshot_size"] == [1280, 4000]
    with Image.open(shot) as img:
        assert img.size == (1280, 4000)  # as tall as the page the probe measured
    assert "<script>" not in report.read_text()  # the report itself is left without the probe


@pytest.mark.parametrize("bad", [{"loaded": 12, "failed": ["Fig. 3"]}, {"page_width": 1900},
                                 {"tables_overflowing": 1}, {"images": 0, "loaded": 0}])
def test_a_missing_image_or_an_overflow_fails(tmp_path, report, bad, capsys):
    code = browser_check.main([str(report), "--browser", str(fake_browser(tmp_path, {**GOOD, **bad}))])
    assert code == 1
    assert not json.loads(capsys.readouterr().out)["ok"]


def test_a_page_where_the_probe_never_reported_is_an_error(tmp_path, report, capsys):
    code = browser_check.main([str(report), "--browser", str(fake_browser(tmp_path, None))])
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "probe reported nothing" in err


def test_no_browser_is_an_error_naming_it(tmp_path, report, capsys):
    assert browser_check.main([str(report), "--browser", str(tmp_path / "no-such-browser")]) == 2
    assert "no browser" in capsys.readouterr().err


def test_the_window_width_is_the_one_asked_for(tmp_path, report, capsys):
    shot = tmp_path / "narrow.png"
    narrow = {**GOOD, "window_width": 720, "page_width": 720}
    args = [str(report), "--window-width", "720", "--screenshot", str(shot),
            "--browser", str(fake_browser(tmp_path, narrow))]
    assert browser_check.main(args) == 0
    with Image.open(shot) as img:
        assert img.width == 720
