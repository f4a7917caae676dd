"""The files of a reproduction that a person reads: ``table.md`` (the table and its
reading) and ``index.html`` (one self-contained page: the table, the reading, every figure
embedded); :func:`write_report` writes them with ``kpis.json`` and ``table.csv``."""

from __future__ import annotations

import base64
import html
import re
from pathlib import Path

from railmpc.outputs import write_atomic
from railmpc.plain import json_text
from railmpc.report.reading import reading
from railmpc.report.reproduce import Reproduction, cell_text, kpis_json, table_columns, table_csv, table_rows


def write_report(rep: Reproduction, folder: Path) -> None:
    """kpis.json, table.csv, table.md and index.html of ``rep`` into ``folder`` (whose
    ``figures/`` the runs filled)."""
    write_atomic(folder / "kpis.json", json_text(kpis_json(rep)))
    write_atomic(folder / "table.csv", table_csv(rep))
    write_atomic(folder / "table.md", table_md(rep))
    write_atomic(folder / "index.html", index_html(rep, folder / "figures"))


def _markdown(paragraph: str) -> str:
    """A reading paragraph (HTML) as markdown."""
    text = re.sub(r"</?b>", "**", paragraph)
    text = re.sub(r"</?code>", "`", text)
    return re.sub(r'<a href="\{interp\}">(.*?)</a>', r"[\1](docs/thesis-interpretation.md)", text)


def table_md(rep: Reproduction) -> str:
    """The reading, then the table."""
    cols = table_columns(rep)
    lines = ["# The thesis's Chapter 8, reproduced by railmpc", ""]
    for p in reading(rep):
        lines += [_markdown(p), ""]
    lines += [
        "| " + " | ".join(h for _, h in cols) + " |",
        "|" + "|".join("---" for _ in cols) + "|",
    ]
    for row in table_rows(rep):
        cells = [cell_text(k, row.get(k)).replace("|", "\\|") for k, _ in cols]
        cells[0] = f"`{cells[0]}`"
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- reading
def _interpretation_link() -> str:
    doc = Path(__file__).resolve().parents[3] / "docs" / "thesis-interpretation.md"
    return doc.as_uri() if doc.exists() else "docs/thesis-interpretation.md"


def _img(path: Path, alt: str) -> str:
    if not path.exists():
        return f"<p><em>{html.escape(alt)}: no figure (the case failed)</em></p>"
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def index_html(rep: Reproduction, fig_dir: Path) -> str:
    """One self-contained page: the table, its reading and every figure (embedded)."""
    cols = table_columns(rep)
    head = "".join(f"<th>{html.escape(h)}</th>" for _, h in cols)
    body = []
    for row in table_rows(rep):
        cls = ' class="fail"' if str(row.get("meets", "")).startswith("FAIL") else ""
        cells = []
        for k, _ in cols:
            text = html.escape(cell_text(k, row.get(k)))
            if k == "case":
                text = f'<a href="#{html.escape(row["case"])}">{text}</a>'
            cells.append(f"<td>{text}</td>")
        body.append(f"<tr{cls}>{''.join(cells)}</tr>")
    link = _interpretation_link()
    paras = "".join(f"<p>{p.replace('{interp}', html.escape(link))}</p>" for p in reading(rep))
    figs = []
    for c in rep.cases:
        kpi = rep.kpis[c.name]
        title = f"{c.name}" + (f" (thesis Fig. {c.figure})" if c.figure else "")
        err = f"<p class='fail'>error: {html.escape(str(kpi.get('error')))}</p>" if kpi.get("error") else ""
        figs.append(
            f'<section id="{html.escape(c.name)}"><h3>{html.escape(title)}</h3>{err}'
            f"{_img(fig_dir / f'{c.name}-response.png', c.name + ' closed-loop response')}"
            f"{_img(fig_dir / f'{c.name}-solve-times.png', c.name + ' computation times')}"
            + (
                _img(fig_dir.parent / "montecarlo" / c.name / "stop_errors.png", c.name + " stop errors over the seeds")
                if c.name in rep.campaigns
                else ""
            )
            + "</section>"
        )
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>railmpc: the thesis's Chapter 8 reproduced</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 1.5em; max-width: 1800px; }}
table {{ border-collapse: collapse; font-size: 12px; }}
th, td {{ border: 1px solid #ccc; padding: 2px 5px; text-align: right; }}
td:nth-child(1), td:nth-child(3), td:last-child {{ text-align: left; }}
th {{ background: #f0f0f0; position: sticky; top: 0; }}
tr.fail td {{ background: #fde2e2; }}
p.fail {{ color: #a00; }}
section img {{ max-width: 49%; vertical-align: top; }}
</style></head><body>
<h1>The thesis's Chapter 8, reproduced by railmpc</h1>
<p>Each row is a built-in scenario (<code>railmpc scenarios</code>). The thesis columns are from its
figure captions. Variants the thesis did not run have none, except the <code>-kalman</code> rows, which
show the thesis's single raw-measurement run of their case. A positive overshoot is past the stop.
Trip delay is past the window's end (min-energy cases; the thesis reports N/A for its min-time ones).
Solve times are this machine's.</p>
{paras}
<table><thead><tr>{head}</tr></thead><tbody>
{"".join(body)}
</tbody></table>
<h2>Figures</h2>
<p>For each case, the two figures the thesis shows: the closed-loop response and the computation time
of each solve.</p>
{"".join(figs)}
</body></html>
"""
