"""Reports of a finished run: learned weights against the true ones, and the recovery
after a payload. Each formula is defined once, here, for the experiments, the ablation
and the scripts."""

from __future__ import annotations

__all__ = [
    "RECOVERY_FACTOR",
    "first_at_or_below",
    "markdown_table",
    "recovery",
    "relative_weight_error",
    "weight_report",
    "weights_markdown",
]

#: Recovered: the tracking MSE is back within this factor of its value before the change.
RECOVERY_FACTOR = 1.1


def first_at_or_below(values: list[float], threshold: float) -> int | None:
    """Index of the first value at or below ``threshold``, or None."""
    return next((i for i, v in enumerate(values) if v <= threshold), None)


def weight_report(model, true_weights) -> list[dict]:
    """Each learned weight beside the true one (Table 1 order), with relative error."""
    rows = []
    names = model.basis.names
    for j, (w, t) in enumerate(zip(model.weights, true_weights, strict=True)):
        for k, (a, b) in enumerate(zip(w.tolist(), t.tolist(), strict=True)):
            rows.append({
                "joint": j + 1, "k": k + 1, "name": names[j][k], "learned": a, "true": b,
                "rel_error": abs(a - b) / abs(b) if b != 0 else None,
            })  # fmt: skip
    return rows


def weights_markdown(rows: list[dict]) -> str:
    """The learned weights beside the true ones, as a Markdown table."""
    lines = ["| joint | k | subsystem | learned | true | rel. error |", "|---|---|---|---|---|---|"]
    for r in rows:
        err = "-" if r["rel_error"] is None else f"{r['rel_error']:.3f}"
        lines.append(f"| {r['joint']} | {r['k']} | `{r['name']}` | {r['learned']:.5g} | {r['true']:.5g} | {err} |")
    return "\n".join(lines) + "\n"


def relative_weight_error(model, true_weights) -> list[float]:
    """||w - w_true|| / ||w_true|| per joint of a basis model."""
    return [((w.detach() - t).norm() / t.norm()).item() for w, t in zip(model.weights, true_weights, strict=True)]


def recovery(mse2: list[float], at: int) -> dict:
    """Spike and repetitions to recover after a change before repetition ``at``."""
    if at <= 0 or at >= len(mse2):
        return {}
    before = mse2[at - 1]
    after = mse2[at:]
    recovered = first_at_or_below(after, RECOVERY_FACTOR * before)
    return {
        "mse_before_payload": before,
        "mse_at_payload": after[0],
        "spike_ratio": after[0] / before,
        "repetitions_to_recover": recovered,
        "recovery_threshold": f"joint-2 MSE back within {RECOVERY_FACTOR:g}x of the repetition before the payload",
    }


def markdown_table(columns: list[str], body: list[list[str]]) -> str:
    """A Markdown table: a header row of ``columns``, then one row per list of cells."""
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cells) + " |" for cells in body]
    return "\n".join(lines) + "\n"
