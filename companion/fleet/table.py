"""The fleet table and its page: ``fleet.csv``, ``fleet.parquet`` (where pyarrow is installed) and
``index.html`` (the table, sortable by any column, each flight linked to its own review) in the batch's
output directory. The columns are flight.COLUMNS; an empty cell is a figure the flight does not have."""

from __future__ import annotations

import csv
import html
import json
import os
from pathlib import Path

from companion.fleet.flight import COLUMNS


def write_csv(rows: list[dict], path: Path) -> None:
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, COLUMNS, extrasaction="ignore")
        w.writeheader()
        for row in rows:
            w.writerow({k: "" if row.get(k) is None else row[k] for k in COLUMNS})
    os.replace(tmp, path)


def write_parquet(rows: list[dict], path: Path) -> bool:
    """False where pyarrow is not installed (`pip install ".[fleet]"`)."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return False
    table = pa.Table.from_pylist([{k: row.get(k) for k in COLUMNS} for row in rows],
                                 schema=_schema(pa, rows))
    tmp = path.with_suffix(".parquet.tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)
    return True


def _schema(pa, rows):
    fields = []
    for k in COLUMNS:
        values = [r.get(k) for r in rows if r.get(k) is not None]
        if values and all(isinstance(v, bool) for v in values):
            t = pa.bool_()
        elif values and all(isinstance(v, int) and not isinstance(v, bool) for v in values):
            t = pa.int64()
        elif values and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
            t = pa.float64()
        else:
            t = pa.string()
        fields.append(pa.field(k, t))
    return pa.schema(fields)


_SORT_JS = """
document.querySelectorAll('th').forEach((th, i) => th.addEventListener('click', () => {
  const body = th.closest('table').tBodies[0];
  const asc = th.dataset.asc !== '1'; th.dataset.asc = asc ? '1' : '0';
  const key = r => { const t = r.cells[i].dataset.v; const n = parseFloat(t); return isNaN(n) ? t : n; };
  [...body.rows].sort((a, b) => { const x = key(a), y = key(b);
    return (x > y ? 1 : x < y ? -1 : 0) * (asc ? 1 : -1); }).forEach(r => body.appendChild(r));
}));
"""


def write_html(rows: list[dict], failed: list[tuple[str, str]], path: Path) -> None:
    head = "".join(f"<th>{html.escape(k)}</th>" for k in COLUMNS)
    body = []
    for row in rows:
        cells = []
        for k in COLUMNS:
            v = row.get(k)
            text = "" if v is None else f"{v:.3g}" if isinstance(v, float) else str(v)
            if k == "flight" and (path.parent / "flights" / str(row.get("key")) / "review" / "report.html").exists():
                text = f'<a href="flights/{html.escape(str(row["key"]))}/review/report.html">{html.escape(text)}</a>'
            else:
                text = html.escape(text)
            cells.append(f'<td data-v="{html.escape("" if v is None else str(v))}">{text}</td>')
        body.append("<tr>" + "".join(cells) + "</tr>")
    bad = "".join(f"<li>{html.escape(f)}: {html.escape(e)}</li>" for f, e in failed)
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>Fleet: {len(rows)} flights</title>"
            "<style>body{font-family:sans-serif}table{border-collapse:collapse}td,th{border:1px solid #ccc;"
            "padding:2px 6px;font-size:12px}th{cursor:pointer;background:#eee}</style></head><body>"
            f"<h1>Fleet: {len(rows)} flights</h1>"
            + (f"<h2>Failed: {len(failed)}</h2><ul id='failed'>{bad}</ul>" if failed else "")
            + f"<table id='fleet'><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"
            f"<script>{_SORT_JS}</script>"
            f"<script type='application/json' id='rows'>{html.escape(json.dumps(rows))}</script></body></html>")
    path.write_text(page)


def write_report(rows: list[dict], failed: list[tuple[str, str]], out_dir: str) -> dict[str, Path]:
    out = Path(out_dir)
    paths = {"csv": out / "fleet.csv", "html": out / "index.html"}
    write_csv(rows, paths["csv"])
    if write_parquet(rows, out / "fleet.parquet"):
        paths["parquet"] = out / "fleet.parquet"
    write_html(rows, failed, paths["html"])
    return paths
