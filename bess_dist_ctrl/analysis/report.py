"""One self-contained HTML page (figures embedded as base64) for a comparison of recorded runs.

The page loads nothing from anywhere (no scripts, style sheets, fonts or images outside it), so it can be
mailed or archived as one file; ``make report-check`` renders it in headless Chromium.
"""

from __future__ import annotations

import base64
import datetime as dt
import html
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from bess_dist_ctrl.analysis.figures import Figure
from grid_sim_node.config import CONFIG_DIR

STYLE = """body{font-family:sans-serif;max-width:1100px;margin:auto;padding:0 8px}
table{border-collapse:collapse;margin:6px 0 18px}
table.results{width:100%;font-variant-numeric:tabular-nums}
caption{caption-side:top;text-align:left;font-size:13px;padding:4px 0}
td,th{border:1px solid #bbb;padding:3px 5px;font-size:13px}
th{background:#f2f2f2;vertical-align:bottom;font-weight:600}
table.results td{text-align:right}table.results td:nth-child(-n+2){text-align:left}
@media (min-width:1000px){table.results td{white-space:nowrap}table.results td:nth-child(2){white-space:normal}}
@media (max-width:999px){table.results td:first-child{overflow-wrap:anywhere}}
@media (max-width:900px){td,th{font-size:11px;padding:2px 3px}}
@media print{body{max-width:none}td,th{font-size:9pt;padding:1px 3px}figure{break-inside:avoid}}
figure{margin:18px 0}img{max-width:100%;height:auto}figcaption{font-size:13px}"""


@dataclass(frozen=True)
class Table:
    """One table of the report: a caption, human headers with units, and the cells as text."""

    caption: str
    headers: tuple[str, ...]
    cells: tuple[tuple[str, ...], ...]

    def markdown(self) -> str:
        """The table as GitHub markdown, caption first."""
        lines = ["| " + " | ".join(self.headers) + " |", "|---|---|" + "---:|" * (len(self.headers) - 2)]
        lines += ["| " + " | ".join(row) + " |" for row in self.cells]
        return f"{self.caption}\n\n" + "\n".join(lines) + "\n"

    def html(self) -> str:
        """The table as an HTML ``<table class="results">`` with its caption."""
        head = "".join(f'<th scope="col">{html.escape(h)}</th>' for h in self.headers)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in self.cells)
        return (f'<table class="results"><caption>{html.escape(self.caption)}</caption>'
                f"<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")


def git_revision(repo: Path | None = None) -> str:
    """``git rev-parse HEAD`` of the project, or ``unknown`` outside a git checkout."""
    repo = repo or CONFIG_DIR.parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 else "unknown"


LINE_KEY = ("In Figs. 5, 7, 8, 9 and 13 the centralised run is drawn wide, pale and solid underneath, the "
            "distributed run narrow, dashed and with open circles on top of it, and a run without BESS dotted "
            "grey. Where the two controllers agree their curves lie on each other, so wherever both ran a panel "
            "below the figure plots distributed minus centralised, with its largest magnitude in the legend. "
            "Limit lines are red and dashed, each named in its legend.")


def write_report(path: Path, tables: Sequence[Table], figures: Sequence[Figure], messages: Sequence[str],
                 metadata: dict[str, str]) -> Path:
    """Write ``report.html`` with the tables, every figure inline and the run metadata."""
    meta = dict(metadata)
    meta.setdefault("git revision", git_revision())
    meta.setdefault("date", dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC"))
    meta_rows = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in meta.items())
    notes = "".join(f"<li>{html.escape(m)}</li>" for m in messages) or "<li>none</li>"
    figs = []
    for fig in figures:
        data = base64.b64encode(fig.path.read_bytes()).decode("ascii")
        figs.append(f'<figure id="{html.escape(fig.key)}"><img alt="{html.escape(fig.title)}" '
                    f'src="data:image/png;base64,{data}"><figcaption>{html.escape(fig.title)}</figcaption></figure>')
    table_html = "".join(t.html() for t in tables) or "<p>No run with a period summary.</p>"
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>BESS distributed control: comparison of recorded runs</title>
<style>{STYLE}</style></head>
<body><h1>Comparison of recorded runs</h1>
<h2>Run metadata</h2><table>{meta_rows}</table>
<h2>Table 2</h2>{table_html}
<h2>Skipped outputs</h2><ul>{notes}</ul>
<h2>Figures</h2><p>{html.escape(LINE_KEY)}</p>{"".join(figs)}
</body></html>
"""
    path.write_text(page)
    return path
