"""One self-contained HTML page (figures embedded as base64) for a comparison of recorded runs."""

from __future__ import annotations

import base64
import datetime as dt
import html
import subprocess
from collections.abc import Sequence
from pathlib import Path

from bess_dist_ctrl.analysis.figures import Figure
from grid_sim_node.config import CONFIG_DIR


def git_revision(repo: Path | None = None) -> str:
    """``git rev-parse HEAD`` of the project, or ``unknown`` outside a git checkout."""
    repo = repo or CONFIG_DIR.parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 else "unknown"


def _markdown_table_to_html(markdown: str) -> str:
    lines = [ln.strip() for ln in markdown.strip().splitlines() if ln.strip().startswith("|")]
    if len(lines) < 2:
        return f"<pre>{html.escape(markdown)}</pre>"

    def cells(line: str) -> list[str]:
        return [html.escape(c.strip()) for c in line.strip("|").split("|")]

    head = "".join(f"<th>{c}</th>" for c in cells(lines[0]))
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in cells(ln)) + "</tr>" for ln in lines[2:])
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def write_report(path: Path, table_md: str, figures: Sequence[Figure], messages: Sequence[str],
                 metadata: dict[str, str]) -> Path:
    """Write ``report.html`` with the table, every figure inline and the run metadata."""
    meta = dict(metadata)
    meta.setdefault("git revision", git_revision())
    meta.setdefault("date", dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC"))
    meta_rows = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in meta.items())
    notes = "".join(f"<li>{html.escape(m)}</li>" for m in messages) or "<li>none</li>"
    figs = []
    for fig in figures:
        data = base64.b64encode(fig.path.read_bytes()).decode("ascii")
        figs.append(f'<figure><img alt="{html.escape(fig.title)}" src="data:image/png;base64,{data}">'
                    f"<figcaption>{html.escape(fig.title)}</figcaption></figure>")
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>BESS distributed control: comparison of recorded runs</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:auto}}table{{border-collapse:collapse}}
td,th{{border:1px solid #bbb;padding:3px 6px;font-size:13px}}img{{max-width:100%}}</style></head>
<body><h1>Comparison of recorded runs</h1>
<h2>Run metadata</h2><table>{meta_rows}</table>
<h2>Table 2</h2>{_markdown_table_to_html(table_md)}
<h2>Skipped outputs</h2><ul>{notes}</ul>
<h2>Figures</h2>{"".join(figs)}
</body></html>
"""
    path.write_text(page)
    return path
