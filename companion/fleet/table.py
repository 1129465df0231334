"""The fleet table and its page: ``fleet.csv``, ``fleet.parquet`` (where pyarrow is installed) and
``index.html`` (the table, sortable by any column, each flight linked to its own review) in the batch's
output directory. The columns are flight.COLUMNS; an empty cell is a figure the flight does not have."""

from __future__ import annotations

import csv
import html
import os
from datetime import datetime
from pathlib import Path

from companion.analysis.review import _SELF_CHECK_END, _SELF_CHECK_HEAD
from companion.analysis.svgplot import arrow_map, data_uri, line_chart
from companion.fleet.flight import COLUMNS
from companion.model.geo import GeoReference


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


# a click on a column's header sorts by it (again: the other way); index.html#sort=COLUMN opens sorted
_SORT_JS = """
document.querySelectorAll('th').forEach((th, i) => th.addEventListener('click', () => {
  const body = th.closest('table').tBodies[0];
  const asc = th.dataset.asc !== '1'; th.dataset.asc = asc ? '1' : '0';
  const key = r => { const t = r.cells[i].dataset.v; const n = parseFloat(t); return isNaN(n) ? t : n; };
  [...body.rows].sort((a, b) => { const x = key(a), y = key(b);
    return (x > y ? 1 : x < y ? -1 : 0) * (asc ? 1 : -1); }).forEach(r => body.appendChild(r));
}));
const wanted = decodeURIComponent(location.hash).match(/^#sort=(.+)$/);
if (wanted) {
  [...document.querySelectorAll('th')].filter(th => th.textContent === wanted[1]).forEach(th => th.click());
}
"""


SITE_RADIUS_M = 20_000.0  # flights whose take-off places are this close share a map


def wind_map_svgs(rows: list[dict]) -> list[str]:
    """Each flight's mean wind as an arrow at its take-off place (its origin), one local map per site (the
    flights within SITE_RADIUS_M of the site's first); an arrow's label is the flight's row in the table."""
    sites: list[tuple[GeoReference, list]] = []
    for i, r in enumerate(rows, 1):
        if r.get("latitude_deg") is None or r.get("wind_mean_n_mps") is None:
            continue
        for ref, members in sites:
            n, e, _ = ref.to_ned(r["latitude_deg"], r["longitude_deg"], 0.0)
            if (n * n + e * e) ** 0.5 <= SITE_RADIUS_M:
                members.append((str(i), e, n, r["wind_mean_e_mps"], r["wind_mean_n_mps"]))
                break
        else:
            sites.append((GeoReference(r["latitude_deg"], r["longitude_deg"], 0.0),
                          [(str(i), 0.0, 0.0, r["wind_mean_e_mps"], r["wind_mean_n_mps"])]))
    return [arrow_map(members, f"mean wind of {len(members)} flight(s) near {ref.lat_deg:.4f}, {ref.lon_deg:.4f} "
                      "(labels: rows of the table)") for ref, members in sites]


def wind_profile_svg(rows: list[dict]) -> str:
    """The valid horizontal wind speed against height above the take-off point, pooled over the flights
    (each bin's mean weighted by its samples), beside each vehicle's own."""
    def pooled(selected):
        acc: dict[float, list[float]] = {}
        for r in selected:
            for h, v, n in r.get("profile") or []:
                a = acc.setdefault(h, [0.0, 0])
                a[0] += v * n
                a[1] += n
        hs = sorted(acc)
        return [acc[h][0] / acc[h][1] for h in hs], hs

    if not any(r.get("profile") for r in rows):
        return ""
    series = [("all flights", *pooled(rows))]
    for vehicle in sorted({r["vehicle"] for r in rows}):
        speed, height = pooled([r for r in rows if r["vehicle"] == vehicle])
        if height:
            series.append((vehicle, speed, height))
    return line_chart(series, "wind speed against height, pooled over flights", "horizontal wind, m/s",
                      "height above take-off, m")


def calibration_svg(rows: list[dict]) -> str:
    """Each vehicle's thrust scale from each flight's own calibration, against the flight's date (a
    drifting scale is a worn prop or a tired battery); flights without a start time are left out."""
    dated = sorted((datetime.fromisoformat(r["start_utc"]), r) for r in rows
                   if r.get("calib_thrust_scale") is not None and r.get("start_utc"))
    if not dated:
        return ""
    t0 = dated[0][0]
    series = []
    for vehicle in sorted({r["vehicle"] for _, r in dated}):
        mine = [(t, r) for t, r in dated if r["vehicle"] == vehicle]
        series.append((vehicle, [(t - t0).total_seconds() / 86400.0 for t, _ in mine],
                       [r["calib_thrust_scale"] for _, r in mine]))
    return line_chart(series, "thrust scale from each flight's own calibration, per vehicle",
                      f"days since {t0.date().isoformat()}", "thrust scale")


def write_html(rows: list[dict], failed: list[tuple[str, str]], path: Path) -> None:
    head = "<th>#</th>" + "".join(f"<th>{html.escape(k)}</th>" for k in COLUMNS)
    body = []
    for i, row in enumerate(rows, 1):
        cells = [f'<td data-v="{i}">{i}</td>']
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
    page = (f"<!doctype html><html lang='en'><head><meta charset='utf-8'><title>Fleet: {len(rows)} flights</title>"
            f"<script>{_SELF_CHECK_HEAD}</script>"
            "<style>body{font-family:sans-serif}table{border-collapse:collapse}td,th{border:1px solid #ccc;"
            "padding:2px 6px;font-size:12px}th{cursor:pointer;background:#eee}</style></head><body>"
            f"<h1>Fleet: {len(rows)} flights</h1>"
            + (f"<h2>Failed: {len(failed)}</h2><ul id='failed'>{bad}</ul>" if failed else "")
            + f"<table id='fleet'><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"
            + "".join(f"<p><img id='{name}' alt='{name}' src='{data_uri(svg)}'></p>"
                      for name, svg in [*((f"map-{k}", m) for k, m in enumerate(wind_map_svgs(rows))),
                                        ("profile", wind_profile_svg(rows)),
                                        ("calibration", calibration_svg(rows))] if svg)
            + f"<script>{_SORT_JS}</script><script>{_SELF_CHECK_END}</script></body></html>")
    path.write_text(page)


def write_report(rows: list[dict], failed: list[tuple[str, str]], out_dir: str) -> dict[str, Path]:
    out = Path(out_dir)
    paths = {"csv": out / "fleet.csv", "html": out / "index.html"}
    write_csv(rows, paths["csv"])
    if write_parquet(rows, out / "fleet.parquet"):
        paths["parquet"] = out / "fleet.parquet"
    write_html(rows, failed, paths["html"])
    return paths
