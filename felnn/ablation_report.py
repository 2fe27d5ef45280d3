"""The ablation's report: mean ± sd over seeds per (learner, condition), as Markdown
tables (``table.md``, ``rules.md``, ``generalization.md``) and plots, one colour per
learner in every figure."""

from __future__ import annotations

import math
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from felnn.reports import markdown_table
from felnn.storage import atomic_write_text

if TYPE_CHECKING:
    from felnn.ablation import AblationConfig

__all__ = ["learner_color", "summarize"]


def learner_color(learner: str) -> str:
    """The colour of a learner in every ablation figure: its place in LEARNERS."""
    from felnn.ablation import LEARNERS

    names = list(LEARNERS)
    return f"C{names.index(learner) % 10}" if learner in names else "0.3"


def _stats(values) -> dict:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    n = len(vals)
    mean = sum(vals) / n if n else None
    sd = math.sqrt(sum((v - mean) ** 2 for v in vals) / (n - 1)) if n > 1 else (0.0 if n else None)
    return {"mean": mean, "sd": sd, "min": min(vals) if n else None, "max": max(vals) if n else None, "n": n,
            "of": len(list(values))}  # fmt: skip


def _fmt(stat: dict, digits: int = 3, integer: bool = False) -> str:
    if stat["mean"] is None:
        return "never"
    text = f"{stat['mean']:.1f} ± {stat['sd']:.1f}" if integer else f"{stat['mean']:.{digits}g} ± {stat['sd']:.2g}"
    if stat["n"] < stat["of"]:
        text += f" ({stat['n']}/{stat['of']})"
    return text


def summarize(config: AblationConfig, jobs: list[dict]) -> dict:
    """Mean ± sd over seeds per (learner, condition), as tables, JSON and plots."""
    rows = []
    for condition in config.conditions:
        for learner in config.learners:
            mine = [j for j in jobs if j["learner"] == learner and j["condition"] == condition]
            row = {"learner": learner, "condition": condition, "seeds": len(mine),
                   "stopped": [j["stopped"] for j in mine if j["stopped"]]}  # fmt: skip
            for key in ("train_rel", "test_rel", "reps_to_10x", "reps_to_100x", "payload_recovery",
                        "payload_recovery_2x", "payload_spike", "ms_ff", "ms_fb", "ms_total"):  # fmt: skip
                row[key] = _stats([j.get(key) for j in mine])
            if all("weight_rel_error" in j for j in mine) and mine:
                row["weight_rel_error"] = _stats([sum(j["weight_rel_error"]) / 3 for j in mine])
            row["generalization"] = {
                str(s): _stats([sum(j["generalization"][str(s)]) / len(j["generalization"][str(s)])
                                for j in mine if "generalization" in j])
                for s in config.speeds
            }  # fmt: skip
            row["curves"] = [j["curve"] for j in mine]
            row["payload_curves"] = [j.get("payload_curve", []) for j in mine]
            row["mode_switch"] = mine[0]["mode_switch"] if mine else None
            row["adapts"] = any(j.get("adapts", False) for j in mine)
            rows.append(row)
    out = Path(config.logdir)
    tables = {
        "table.md": _main_table(rows),
        "rules.md": _rules_table(rows),
        "generalization.md": _gen_table(config, rows),
    }
    for name, text in tables.items():
        atomic_write_text(out / name, text)
    figures = _plots(config, rows, out)
    from felnn import __version__

    return {"schema": 1, "felnn_version": __version__, "config": asdict(config), "rows": rows,
            "tables": list(tables), "figures": figures}  # fmt: skip


def _recovery_cell(row: dict) -> str:
    """Repetitions after the payload until the MSE is back within 2x, then 1.1x."""
    return f"{_fmt(row['payload_recovery_2x'], integer=True)} / {_fmt(row['payload_recovery'], integer=True)}"


def _main_table(rows: list[dict]) -> str:
    columns = ["condition", "learner", "train MSE / PD", "test MSE / PD", "reps to 10x",
               "payload: reps to 2x / to 1.1x", "ms V_i (V²)", "ms V_f (V²)", "ms V (V²)"]  # fmt: skip
    body = [
        [r["condition"], r["learner"], _fmt(r["train_rel"]), _fmt(r["test_rel"]), _fmt(r["reps_to_10x"], integer=True),
         _recovery_cell(r) if r["adapts"] else "n/a (fixed)", _fmt(r["ms_ff"]), _fmt(r["ms_fb"]), _fmt(r["ms_total"])]
        for r in rows
    ]  # fmt: skip
    return markdown_table(columns, body)


def _rules_table(rows: list[dict]) -> str:
    columns = ["condition", "rule", "reps to 10x", "reps to 100x", "final MSE / PD", "test MSE / PD",
               "payload: reps to 2x / to 1.1x", "weight error"]  # fmt: skip
    body = [
        [r["condition"], {"basis": "paper (Table 2)"}.get(r["learner"], r["learner"].removeprefix("basis_")),
         _fmt(r["reps_to_10x"], integer=True), _fmt(r["reps_to_100x"], integer=True), _fmt(r["train_rel"]),
         _fmt(r["test_rel"]), _recovery_cell(r), _fmt(r["weight_rel_error"])]
        for r in rows
        if "weight_rel_error" in r and r["learner"] != "direct_inverse"
    ]  # fmt: skip
    return markdown_table(columns, body)


def _gen_table(config: AblationConfig, rows: list[dict]) -> str:
    columns = ["condition", "learner", *(f"{s:g}x speed" for s in config.speeds)]
    body = [[r["condition"], r["learner"], *(_fmt(r["generalization"][str(s)]) for s in config.speeds)] for r in rows]
    return markdown_table(columns, body)


def _plots(config: AblationConfig, rows: list[dict], out: Path) -> list[str]:
    from felnn.figures import plt, save_figure

    names = []
    for name, draw in (("learning_curves.png", _curve_panel), ("generalization.png", _generalization_panel)):
        n = len(config.conditions)
        fig, axes = plt.subplots(1, n, figsize=(6 * n, 4.8), squeeze=False)
        for ax, condition in zip(axes[0], config.conditions, strict=True):
            draw(ax, config, [r for r in rows if r["condition"] == condition], condition)
            ax.set_yscale("log")
        # One legend for the figure, below the panels: it covers no data, and it lists
        # every learner that any panel drew, each once, in LEARNERS order.
        seen = {}
        for ax in axes[0]:
            for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
                seen.setdefault(label, handle)
        if seen:
            fig.legend(seen.values(), seen.keys(), loc="lower center", ncol=min(len(seen), 5), fontsize=7,
                       frameon=False)  # fmt: skip
            fig.tight_layout(rect=(0, 0.06 * (1 + (len(seen) - 1) // 5), 1, 1))
        save_figure(fig, out / name, layout=False)
        names.append(name)
    return names


def _curve_panel(ax, config: AblationConfig, rows: list[dict], condition: str) -> None:
    phases = (
        ("curves", 1, config.repetitions),
        ("payload_curves", config.repetitions + 1, config.repetitions + config.payload_repetitions),
    )
    for r in rows:
        color = learner_color(r["learner"])
        for phase, start, end in phases:
            curves = [c for c in r[phase] if c]
            if not curves:
                continue
            length = min(len(c) for c in curves)
            stacked = torch.tensor([c[:length] for c in curves])
            mean, low, high = stacked.mean(0), stacked.min(0).values, stacked.max(0).values
            style = "-" if r["adapts"] else ":"
            if length < end - start + 1:
                # A fixed controller repeats itself: its last repetition, drawn flat.
                pad = end - start + 1 - length
                mean, low, high = (torch.cat([x, x[-1:].expand(pad)]) for x in (mean, low, high))
                style = ":"
            x = range(start, end + 1)
            ax.plot(x, mean, style, color=color, label=r["learner"] if phase == "curves" else None)
            ax.fill_between(x, low, high, color=color, alpha=0.2)
    switch = next((r["mode_switch"] for r in rows if r["mode_switch"]), None)
    if switch:
        ax.axvline(switch + 0.5, color="0.5", lw=0.8, ls=":")
        ax.text(switch + 0.5, 0.3, " direct inverse: control mode", fontsize=7, va="top", color="0.4")
    ax.axvline(config.repetitions + 0.5, color="k", lw=0.8, ls="--")
    ax.text(config.repetitions + 0.5, 1.0, " payload", fontsize=8, va="top")
    ax.set_xlabel("repetition (6 s each)")
    ax.set_ylabel("joint-2 MSE / PD alone")
    ax.set_title(f"{condition}: learning curves (mean, min-max over seeds)")


def _generalization_panel(ax, config: AblationConfig, rows: list[dict], condition: str) -> None:
    for r in rows:
        stats = [r["generalization"][str(s)] for s in config.speeds]
        if r["learner"] == "pd" or any(s["mean"] is None for s in stats):
            continue
        mean = [s["mean"] for s in stats]
        yerr = [[m - s["min"] for m, s in zip(mean, stats, strict=True)],
                [s["max"] - m for m, s in zip(mean, stats, strict=True)]]  # fmt: skip
        ax.errorbar(config.speeds, mean, yerr=yerr, marker="o", capsize=3, label=r["learner"],
                    color=learner_color(r["learner"]))  # fmt: skip
    ax.axhline(1.0, color="k", lw=0.8, ls=":")
    ax.set_xlabel("speed / training speed")
    ax.set_ylabel("joint-2 MSE / PD alone (unseen trajectories)")
    ax.set_title(f"{condition}: unseen trajectories (mean over seeds, min-max bars)")
