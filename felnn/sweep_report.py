"""A finished sweep as a table, ``results.json`` and plots.

Cells are the grid's combinations; each cell's seeds give mean and sd. A seed learned
stably when it did not stop and its final mean square tracking error (mean over
joints) is at most :data:`felnn.sweep.STABLE_RATIO` times its first repetition's.
"""

from __future__ import annotations

import json
import math
import statistics
from pathlib import Path

from felnn import __version__
from felnn.reports import markdown_table
from felnn.storage import atomic_write_text

__all__ = ["cells", "summarize"]


def _hashable(value):
    return json.dumps(value, sort_keys=True) if isinstance(value, (list, dict)) else value


def _cell_key(sweep, point: dict) -> tuple:
    return tuple(_hashable(point[k]) for k in sweep.grid)


def _stats(values: list[float]) -> tuple[float | None, float | None]:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    if not vals:
        return None, None
    return statistics.fmean(vals), (statistics.stdev(vals) if len(vals) > 1 else 0.0)


def _mean(row) -> float | None:
    return None if row is None else sum(row) / len(row)


def cells(sweep, results: list[dict]) -> list[dict]:
    """One record per grid cell, in grid order: its seeds' stability and mean ± sd."""
    grouped: dict[tuple, list[dict]] = {}
    for r in results:
        grouped.setdefault(_cell_key(sweep, r["point"]), []).append(r)
    out = []
    for rs in grouped.values():
        finals = [_mean(r["mse_final"]) if r["stopped"] is None else None for r in rs]
        ratios = [r["final_over_first"] for r in rs]
        tests = [_mean(r["test_mse"]) if r["stopped"] is None and r["test_mse"] is not None else None for r in rs]
        out.append({
            **dict(zip(sweep.grid, (rs[0]["point"][k] for k in sweep.grid), strict=True)),
            "seeds": len(rs),
            "stable": sum(r["stable"] for r in rs),
            "stopped": sum(r["stopped"] is not None for r in rs),
            "final_mse": _stats(finals),
            "final_over_first": _stats(ratios),
            "test_mse": _stats(tests),
        })  # fmt: skip
    return out


def _fmt(pair) -> str:
    mean, sd = pair
    return "–" if mean is None else f"{mean:.3g} ± {sd:.2g}"


def _table(sweep, rows: list[dict]) -> str:
    columns = [*sweep.grid, "stable / seeds", "diverged", "final MSE (rad²)", "final / first", "test MSE (rad²)"]
    body = [[*(str(r[k]) for k in sweep.grid), f"{r['stable']} / {r['seeds']}", str(r["stopped"]),
             _fmt(r["final_mse"]), _fmt(r["final_over_first"]), _fmt(r["test_mse"])] for r in rows]  # fmt: skip
    return markdown_table(columns, body)


def _stability_map(sweep, rows: list[dict], path: Path) -> Path | None:
    """Share of stable seeds over the grid's first two fields (the others pooled), with
    the final / first MSE written in each cell: the mean over its seeds (the median of
    those means where other fields are pooled)."""
    from felnn.figures import plt, save_figure

    names = list(sweep.grid)
    if not rows:
        return None
    xs = sweep.grid[names[0]]
    ys = sweep.grid[names[1]] if len(names) > 1 else [None]
    share = [[0.0] * len(xs) for _ in ys]
    label = [[""] * len(xs) for _ in ys]
    for iy, y in enumerate(ys):
        for ix, x in enumerate(xs):
            mine = [r for r in rows if _hashable(r[names[0]]) == _hashable(x)
                    and (y is None or _hashable(r[names[1]]) == _hashable(y))]  # fmt: skip
            seeds = sum(r["seeds"] for r in mine)
            share[iy][ix] = sum(r["stable"] for r in mine) / seeds if seeds else math.nan
            ratios = [r["final_over_first"][0] for r in mine if r["final_over_first"][0] is not None]
            label[iy][ix] = f"{statistics.median(ratios):.2g}" if ratios else "div."
    fig, ax = plt.subplots(figsize=(1.0 + 0.9 * len(xs), 1.2 + 0.6 * len(ys)))
    image = ax.imshow(share, cmap="RdYlGn", vmin=0.0, vmax=1.0, origin="lower", aspect="auto")
    for iy in range(len(ys)):
        for ix in range(len(xs)):
            ax.text(ix, iy, label[iy][ix], ha="center", va="center", fontsize=7)
    ax.set_xticks(range(len(xs)), [str(x) for x in xs])
    ax.set_xlabel(names[0])
    if len(names) > 1:
        ax.set_yticks(range(len(ys)), [str(y) for y in ys])
        ax.set_ylabel(names[1])
    else:
        ax.set_yticks([])
    ax.set_title(f"{sweep.experiment}: share of seeds learning stably\n(text: final / first MSE, mean over seeds)",
                 fontsize=9)  # fmt: skip
    fig.colorbar(image, ax=ax, label="stable share")
    return save_figure(fig, path)


def _curves(sweep, results: list[dict], path: Path) -> Path:
    """Mean over seeds of each cell's learning curve (mean MSE over joints), log scale."""
    from felnn.figures import plt, save_figure

    grouped: dict[tuple, list[list[float]]] = {}
    for r in results:
        if r["stopped"] is None:
            grouped.setdefault(_cell_key(sweep, r["point"]), []).append([sum(row) / len(row) for row in r["curve"]])
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for key, curves in list(grouped.items())[:24]:
        length = min(len(c) for c in curves)
        mean = [statistics.fmean(c[i] for c in curves) for i in range(length)]
        ax.semilogy(range(1, length + 1), mean, lw=1, label=", ".join(f"{k}={v}" for k, v in zip(sweep.grid, key,
                                                                                                strict=True)))  # fmt: skip
    ax.set_xlabel("repetition")
    ax.set_ylabel("MSE, mean over joints (rad²)")
    if len(grouped) <= 12:
        ax.legend(fontsize=6)
    ax.set_title(f"{sweep.experiment}: learning curves (mean over seeds; diverged seeds left out)", fontsize=9)
    return save_figure(fig, path)


def summarize(sweep, results: list[dict]) -> dict:
    """Write ``table.md``, ``stability.png`` and ``curves.png`` to ``sweep.out``; return
    the summary (what ``results.json`` holds)."""
    from felnn.sweep import SWEEP_SCHEMA

    out = Path(sweep.out)
    rows = cells(sweep, results)
    atomic_write_text(out / "table.md", _table(sweep, rows))
    _stability_map(sweep, rows, out / "stability.png")
    _curves(sweep, results, out / "curves.png")
    return {
        "schema": SWEEP_SCHEMA, "felnn_version": __version__, "experiment": sweep.experiment, "grid": sweep.grid,
        "seeds": sweep.seeds, "settings": sweep.settings, "perturbation": sweep.perturbation,
        "cells": rows, "points": results,
    }  # fmt: skip
