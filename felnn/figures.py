"""The paper's figures (7-12) from a run's history and results, as PNG files."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from felnn.storage import atomic_savefig

__all__ = ["add_to_writer", "experiment_figures", "fig7", "plt", "save_figure", "trajectory_figure"]


def save_figure(fig, path: Path, layout: bool = True) -> Path:
    """Lay out (unless ``layout=False``: the caller did), write atomically as PNG
    (110 dpi) and close a figure; returns ``path``."""
    if layout:
        fig.tight_layout()
    atomic_savefig(fig, path, dpi=110)
    plt.close(fig)
    return path


def trajectory_figure(
    traces_before: dict,
    traces_after: dict,
    title: str,
    path: Path,
    labels: tuple[str, str] = ("(a) before learning", "(b) after learning"),
) -> Path:
    """Desired (chain) and realized (solid) angles, before and after (Figs. 8 and 10)."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    for ax, tr, label in ((axes[0], traces_before, labels[0]), (axes[1], traces_after, labels[1])):
        t = tr["t"]
        for j in range(tr["q"].shape[1]):
            (line,) = ax.plot(t, tr["q"][:, j], label=f"joint {j + 1}")
            ax.plot(t, tr["q_desired"][:, j], "-.", color=line.get_color(), lw=1)
        ax.set_title(label)
        ax.set_xlabel("time (s)")
    axes[0].set_ylabel("angle (rad)")
    axes[0].legend(fontsize=8)
    fig.suptitle(title + "  (chain: desired, solid: realized)")
    return save_figure(fig, path)


def _voltage_figure(before: dict, after: dict, joint: int, path: Path) -> Path:
    fig, axes = plt.subplots(3, 2, figsize=(10, 6), sharex=True, sharey="row")
    for col, (tr, label) in enumerate(((before, "(a) before"), (after, "(b) after"))):
        for row, (key, name) in enumerate(
            (("v_ff", "V_i (feedforward)"), ("v_fb", "V_f (feedback)"), ("v", "V (total)"))
        ):
            axes[row, col].plot(tr["t"], tr[key][:, joint])
            axes[row, col].set_ylabel(f"{name} (V)" if col == 0 else "")
            axes[row, col].axhline(0, color="k", lw=0.5)
        axes[0, col].set_title(label + " learning")
        axes[2, col].set_xlabel("time (s)")
    fig.suptitle(f"Fig. 9: voltages of motor {joint + 1}")
    return save_figure(fig, path)


def _mse_figure(results: dict, path: Path, payload_at=None) -> Path:
    fig, ax = plt.subplots(figsize=(6, 3.6))
    mse2 = results["mse_joint2"]
    t_min = [6.0 * (i + 1) / 60.0 for i in range(len(mse2))]
    ax.semilogy(t_min, mse2)
    if payload_at is not None:
        ax.axvline(6.0 * payload_at / 60.0, color="r", ls="--", label="payload attached")
        ax.legend()
    ax.set_xlabel("learning time (min)")
    ax.set_ylabel("joint-2 MSE (rad$^2$)")
    ax.set_title(f"{results['config']['name']}: joint-2 mean square error")
    return save_figure(fig, path)


def _fig11(results: dict, history, path: Path) -> Path:
    fig, axes = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    mse2 = results["mse_joint2"]
    at = results["config"]["payload_at"]
    t_min = [6.0 * (i + 1) / 60.0 for i in range(len(mse2))]
    axes[0].semilogy(t_min, mse2)
    axes[0].set_ylabel("joint-2 MSE (rad$^2$)")
    reps = sorted(history.weights)
    w2 = [history.weights[r][1].tolist() for r in reps]
    tw = [6.0 * (r + 1) / 60.0 for r in reps]
    for k in range(len(w2[0])):
        axes[1].plot(tw, [w[k] for w in w2], lw=1)
    axes[1].set_ylabel("joint-2 weights (V per unit)")
    axes[1].set_xlabel("learning time (min)")
    for ax in axes:
        ax.axvline(6.0 * at / 60.0, color="r", ls="--")
    axes[0].set_title("Fig. 11: payload attached at the dashed line")
    return save_figure(fig, path)


def _fig12(results: dict, path: Path) -> Path:
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    reps = range(1, len(results["ms_ff"]) + 1)
    t_min = [6.0 * r / 60.0 for r in reps]
    for key, label in (("ms_ff", "V_i$^2$"), ("ms_fb", "V_f$^2$"), ("ms_total", "V$^2$")):
        axes[0].plot(t_min, [row[0] for row in results[key]], label=label)
    axes[0].set_xlabel("learning time (min)")
    axes[0].set_ylabel("mean square, motor 1 (V$^2$)")
    axes[0].legend()
    axes[0].set_title("(a) mean squares, motor 1")
    contrib = results.get("contributions_joint1")
    if contrib:
        fb = results["ms_fb_last"][0] ** 0.5
        vals = [*contrib, fb]
        total = sum(vals)
        axes[1].bar(range(1, len(vals) + 1), [100 * v / total for v in vals])
        names = [w["name"] for w in results.get("weights", []) if w["joint"] == 1]
        if len(names) != len(contrib):
            names = [str(k) for k in range(1, len(contrib) + 1)]
        axes[1].set_xticks(range(1, len(vals) + 1), [*names, "feedback"], fontsize=6, rotation=90)
        axes[1].set_ylabel("% of total (mean |w f|)")
        axes[1].set_title(f"(b) contribution of the {len(contrib)} subsystems, motor 1")
    return save_figure(fig, path)


def fig7(results_exp1: dict, results_exp2: dict, path: Path) -> Path:
    """Fig. 7: joint-2 MSE over learning time, Exp I against Exp II."""
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for res, label in ((results_exp1, "(a) Exp I, tau = 1000 s"), (results_exp2, "(b) Exp II, Table 2")):
        mse2 = res["mse_joint2"]
        ax.semilogy([6.0 * (i + 1) / 60.0 for i in range(len(mse2))], mse2, label=label)
    ax.set_xlabel("learning time (min)")
    ax.set_ylabel("joint-2 MSE (rad$^2$)")
    ax.legend()
    ax.set_title("Fig. 7")
    return save_figure(fig, path)


def experiment_figures(config, history, results: dict, test_traces: dict | None) -> list[Path]:
    """All figures a run can draw; returns their paths."""
    out = config.out_dir
    paths = [_mse_figure(results, out / "mse.png", config.payload_at)]
    first, last = (min(history.traces), max(history.traces)) if history.traces else (None, None)
    if first != last:
        before, after = history.traces[first], history.traces[last]
        paths.append(trajectory_figure(before, after, "Fig. 8: training pattern", out / "fig8_training.png"))
        paths.append(_voltage_figure(before, after, 1, out / "fig9_voltages.png"))
    if test_traces is not None:
        paths.append(
            trajectory_figure(
                test_traces["before"], test_traces["after"], "Fig. 10: test pattern", out / "fig10_test.png"
            )
        )
    if config.payload_at is not None and len(results["mse_joint2"]) > config.payload_at and history.weights:
        paths.append(_fig11(results, history, out / "fig11_payload.png"))
    paths.append(_fig12(results, out / "fig12_mean_squares.png"))
    other = {"exp2": "exp1", "exp1": "exp2"}.get(config.name)
    other_json = out.parent / (other or "") / "results.json"
    if other and other_json.exists():
        try:
            other_results = json.loads(other_json.read_text())
            curve = other_results["mse_joint2"]
            if not (isinstance(curve, list) and all(isinstance(v, (int, float)) for v in curve)):
                raise ValueError("mse_joint2 is not a list of numbers")
        except (OSError, ValueError, KeyError, TypeError):
            other_results = None  # a damaged or foreign file: Fig. 7 needs both runs
        if other_results is not None:
            pair = {config.name: results, other: other_results}
            paths.append(fig7(pair["exp1"], pair["exp2"], out / "fig7_exp1_vs_exp2.png"))
    return paths


def add_to_writer(writer, path: Path) -> None:
    """Put a PNG into TensorBoard as an image (tag ``figures/<name>``)."""
    import numpy as np

    img = plt.imread(path)
    writer.add_image(f"figures/{path.stem}", np.asarray(img)[..., :3], dataformats="HWC")
