"""A wind reference (a mast, a tower, a handheld anemometer) and how a service log scores against it.

The reference is a CSV file with a header: a time column, ``t_boot_s`` (the vehicle's boot clock, s) or
``t_s`` (the same clock under another name), and the wind as the NED velocity of the air, ``wind_n``,
``wind_e``, ``wind_d`` (m/s, down positive). Other columns are kept by name (a mast's other heights, an
autopilot's own estimate) for comparison.

A mast stands metres to tens of metres from the vehicle and stamps whole seconds, so samples are not
comparable one by one: the score is over **block means** of the horizontal wind vector (10 s and 60 s
blocks from the start of the scored window), as in the mast flight's README
(``../shared/data/real-flights/dji-phantom4-mast/``):

- the last block may be shorter than the others (it is counted, as in the README's figures);
- a block of the estimate is the mean of its samples where the service vouched for the wind; it is
  scored when at least ``MIN_BLOCK_VALID`` of its reference rows had a valid estimate;
- RMSE = sqrt(mean over scored blocks of |mean(estimate) - mean(reference)|^2), horizontal vector;
- coverage: the share of scored blocks whose mean N and mean E errors are both inside
  ``2 sqrt(sigma^2 + sigma_ref^2)``, sigma^2 the block mean of the service's own variance of that axis and
  sigma_ref the reference's 1-sigma (a mast's sonic against another: about 0.4 m/s per axis);
- valid share: of the reference rows in the window, those at which the estimate was valid.
The vertical is scored the same way, on its own validity flag.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.logs.reader import read_messages, stamp_s

MIN_BLOCK_VALID = 0.5  # of a block's reference rows, with a valid estimate, for the block to be scored
TIME_COLUMNS = ("t_boot_s", "t_s")


class ReferenceError_(ValueError):
    """A reference file that cannot be read: its message names the file and what is wrong."""


@dataclass
class ReferenceWind:
    t_s: np.ndarray  # vehicle boot clock
    wind_ned_mps: np.ndarray  # (N, 3)
    columns: dict[str, np.ndarray] = field(default_factory=dict)  # every other numeric column by name
    path: str = ""

    def column_wind(self, suffix: str) -> np.ndarray | None:
        """``wind_n{suffix}``, ``wind_e{suffix}``, ``wind_d{suffix}`` (or ``{prefix}wind_*`` with a
        trailing underscore in ``suffix``) as (N, 3), or None where the file lacks them."""
        names = ([f"{suffix}wind_{a}" for a in "ned"] if suffix.endswith("_") else
                 [f"wind_{a}{suffix}" for a in "ned"])
        if not all(n in self.columns for n in names):
            return None
        return np.column_stack([self.columns[n] for n in names])


def load_reference_wind(path: str | Path) -> ReferenceWind:
    """Read a reference CSV (module docstring); rows with a non-finite wind are dropped."""
    path = Path(path)
    try:
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise ReferenceError_(f"{path}: cannot read the reference wind: {exc}") from exc
    if not rows:
        raise ReferenceError_(f"{path}: no rows")
    header = list(rows[0].keys())
    time_col = next((c for c in TIME_COLUMNS if c in header), None)
    missing = [c for c in ("wind_n", "wind_e", "wind_d") if c not in header]
    if time_col is None or missing:
        raise ReferenceError_(f"{path}: needs a time column ({' or '.join(TIME_COLUMNS)}) and wind_n, wind_e, "
                              f"wind_d (m/s, NED velocity of the air); it has {', '.join(header)}")
    columns: dict[str, np.ndarray] = {}
    for name in header:
        try:
            columns[name] = np.array([float(r[name]) if r[name] not in ("", None) else math.nan for r in rows])
        except ValueError:
            continue  # a text column (a UTC stamp): not needed
    t = columns.pop(time_col)
    wind = np.column_stack([columns[c] for c in ("wind_n", "wind_e", "wind_d")])
    keep = np.isfinite(t) & np.all(np.isfinite(wind), axis=1)
    if keep.sum() < 2:
        raise ReferenceError_(f"{path}: fewer than two rows with a finite time and wind")
    if np.any(np.diff(t[keep]) <= 0):
        raise ReferenceError_(f"{path}: the time column {time_col} is not increasing")
    return ReferenceWind(t[keep], wind[keep], {k: v[keep] for k, v in columns.items()}, str(path))


@dataclass
class WindSeries:
    """The service's /wind records of one log, on the vehicle clock."""

    t_s: np.ndarray
    wind_ned_mps: np.ndarray
    sigma_ned_mps: np.ndarray
    valid: np.ndarray
    valid_vertical: np.ndarray


def wind_series(log: str | Path, topic: str = "/wind") -> WindSeries:
    t, w, s, v, vv = [], [], [], [], []
    for _, _, p in read_messages(str(log), (topic,)):
        t.append(stamp_s(p))
        w.append([math.nan if x is None else x for x in p["wind_ned_mps"]])
        s.append([math.nan if x is None else x for x in p["sigma_ned_mps"]])
        v.append(bool(p["valid"]))
        vv.append(bool(p.get("valid_vertical", False)))
    return WindSeries(np.array(t), np.array(w).reshape(-1, 3), np.array(s).reshape(-1, 3), np.array(v, bool),
                      np.array(vv, bool))


def on_reference_grid(series: WindSeries, t_s: np.ndarray) -> WindSeries:
    """The newest record at or before each of ``t_s`` (none before the first record: not valid)."""
    i = np.searchsorted(series.t_s, t_s, side="right") - 1
    have = i >= 0
    i = np.clip(i, 0, max(len(series.t_s) - 1, 0))
    if len(series.t_s) == 0:
        n = len(t_s)
        nan = np.full((n, 3), math.nan)
        return WindSeries(t_s, nan, nan, np.zeros(n, bool), np.zeros(n, bool))
    return WindSeries(t_s, series.wind_ned_mps[i], series.sigma_ned_mps[i], series.valid[i] & have,
                      series.valid_vertical[i] & have)


@dataclass
class BlockScore:
    seconds: float
    blocks: int  # in the window
    scored: int  # with enough valid rows
    rmse_mps: float  # horizontal vector (or vertical) RMSE of block means; nan where none scored
    coverage: float  # share of scored blocks inside 2 sigma (widened by the reference's sigma); nan: none
    # the same inside the estimate's own 2 sigma, without the reference's allowance (issue 37: with the filter's
    # sigma set to zero, the 0.4 m/s allowance alone held 88% of an inversion's blocks)
    coverage_bare: float = math.nan


def block_score(t_s: np.ndarray, err: np.ndarray, valid: np.ndarray, var: np.ndarray | None, seconds: float,
                t_from_s: float, sigma_ref_mps: float) -> BlockScore:
    """Score ``err`` (estimate - reference, (N, k)) in blocks of ``seconds`` from ``t_from_s`` (module
    docstring). ``var`` (N, k): the estimate's variance per axis, for the coverage; None: no coverage."""
    k = np.floor((t_s - t_from_s) / seconds + 1e-9).astype(int)
    full = int(k.max()) + 1 if len(k) else 0  # the last block may be short (the README's figures count it)
    sq, inside, bare, scored = [], [], [], 0
    for b in range(full):
        rows = k == b
        ok = rows & valid
        if rows.sum() == 0 or ok.sum() < MIN_BLOCK_VALID * rows.sum():
            continue
        scored += 1
        e = err[ok].mean(axis=0)
        sq.append(float(e @ e))
        if var is not None:
            own = var[ok].mean(axis=0)
            inside.append(bool(np.all(np.abs(e) <= 2.0 * np.sqrt(own + sigma_ref_mps**2))))
            bare.append(bool(np.all(np.abs(e) <= 2.0 * np.sqrt(own))))
    rmse = math.sqrt(sum(sq) / len(sq)) if sq else math.nan
    cover = sum(inside) / len(inside) if inside else math.nan
    return BlockScore(seconds, full, scored, rmse, cover, sum(bare) / len(bare) if bare else math.nan)


@dataclass
class ReferenceScore:
    t_from_s: float
    t_to_s: float
    valid_share: float
    valid_vertical_share: float
    horizontal: dict[float, BlockScore]
    vertical: dict[float, BlockScore]


def score_against_reference(series: WindSeries, ref: ReferenceWind, t_from_s: float, t_to_s: float = math.inf,
                            block_s: tuple[float, ...] = (10.0, 60.0), sigma_ref_mps: float = 0.4) -> ReferenceScore:
    """The log's wind against the reference over [t_from_s, t_to_s] of the vehicle clock (module docstring)."""
    sel = (ref.t_s >= t_from_s - 1e-9) & (ref.t_s <= t_to_s + 1e-9)
    t = ref.t_s[sel]
    est = on_reference_grid(series, t)
    err = est.wind_ned_mps - ref.wind_ned_mps[sel]
    var = est.sigma_ned_mps**2
    horizontal = {s: block_score(t, err[:, :2], est.valid, var[:, :2], s, t_from_s, sigma_ref_mps) for s in block_s}
    vertical = {s: block_score(t, err[:, 2:], est.valid_vertical, var[:, 2:], s, t_from_s, sigma_ref_mps)
                for s in block_s}
    n = max(len(t), 1)
    return ReferenceScore(t_from_s, float(t[-1]) if len(t) else t_from_s, float(est.valid.sum() / n),
                          float(est.valid_vertical.sum() / n), horizontal, vertical)


def constant_series(t_s: np.ndarray, wind_ned_mps: np.ndarray, valid_vertical: bool = True) -> WindSeries:
    """A wind series of given values, valid everywhere, no sigma: for the reference's own comparisons
    (assuming no wind, the autopilot's estimate, the mast's other sonics)."""
    n = len(t_s)
    w = np.broadcast_to(np.asarray(wind_ned_mps, float), (n, 3)).copy()
    return WindSeries(np.asarray(t_s, float), w, np.zeros((n, 3)), np.ones(n, bool), np.full(n, valid_vertical))
