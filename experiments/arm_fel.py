"""FEL on any serial arm from a URDF: every rule on the KUKA iiwa and the Franka Panda.

For each robot and rule, ``felnn.run_experiment`` trains on ``felnn.exciting_pattern(plant)``
(12 s) for ``--repetitions`` repetitions with PD gains from ``PDController.for_plant`` and
the arm's regressor basis reduced to base parameters (``plant.basis()``), then tests on
``felnn.test_pattern(plant)`` (another movement, about twice as fast). Every MSE is
divided by PD alone on the same movement. Writes ``<out>/arms.md``, ``<out>/arms.json``
and ``<out>/arm_learning.png`` (joint MSE / PD per repetition, RLS).

    python experiments/arm_fel.py [--robots iiwa,panda] [--rules paper,normalized,nlms,rls]
                                  [--repetitions 10] [--out runs/arms]
"""

import argparse
import time
from pathlib import Path

import felnn
from felnn.builders import make_plant, make_trajectory
from felnn.experiments import evaluate
from felnn.figures import plt, save_figure
from felnn.storage import atomic_write_json, atomic_write_text

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--robots", default="iiwa,panda", help="comma-separated names or URDF paths")
ap.add_argument("--rules", default="paper,normalized,nlms,rls")
ap.add_argument("--repetitions", type=int, default=10)
ap.add_argument("--out", default="runs/arms")
args = ap.parse_args()
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)


def first(curve, level):
    """1-based repetition at which every joint is at or below ``level`` of PD, or None."""
    return next((r + 1 for r, row in enumerate(curve) if max(row) <= level), None)


rows, curves = [], {}
for robot in args.robots.split(","):
    base = felnn.ExperimentConfig.preset("exp2", robot=robot, figures=False)
    plant = make_plant(base)
    pd_train = evaluate(None, make_trajectory("training", base, plant), base).mse[0]
    plant.close()
    for rule in args.rules.split(","):
        config = felnn.ExperimentConfig.preset(
            "exp2", robot=robot, rule=rule, repetitions=args.repetitions, figures=False,
            logdir=str(out), name=f"{Path(robot).stem}_{rule}",
        )  # fmt: skip
        t0 = time.perf_counter()
        res = felnn.run_experiment(config, resume=False)
        wall = time.perf_counter() - t0
        curve = [[m / p for m, p in zip(row, pd_train.tolist())] for row in res["mse"]]
        test = [b / a for a, b in zip(res["test_mse_after"], res["test_mse_before"])] if res["test_mse_after"] else None
        rows.append({
            "robot": robot, "rule": rule, "stopped": res["stopped"], "pd_mse": pd_train.tolist(),
            "final_ratio": [1 / c for c in curve[-1]] if curve else None, "reps_to_10x": first(curve, 0.1),
            "reps_to_100x": first(curve, 0.01), "test_ratio": test, "weight_error": res.get("weight_rel_error"),
            "wall_s": wall, "curve": curve,
        })  # fmt: skip
        curves[(robot, rule)] = curve
        print(robot, rule, f"{wall:.0f} s", res["stopped"], flush=True)


def fmt(values, f="{:.0f}"):
    return " / ".join(f.format(v) for v in values) if values else "-"


lines = [
    "| robot | rule | PD MSE per joint (rad²) | MSE after / PD, as a gain per joint | reps to 10x / 100x (every joint) "
    "| test-movement gain per joint | weight error per joint | wall (s) |",
    "|---|---|---|---|---|---|---|---|",
]
for r in rows:
    lines.append(
        f"| {r['robot']} | {r['rule']} | {fmt(r['pd_mse'], '{:.2g}')} | {fmt(r['final_ratio'])}x "
        f"| {r['reps_to_10x'] or 'never'} / {r['reps_to_100x'] or 'never'} | {fmt(r['test_ratio'], '{:.3g}')}x "
        f"| {fmt(r['weight_error'], '{:.2f}')} | {r['wall_s']:.0f} |"
    )
atomic_write_text(out / "arms.md", "\n".join(lines) + "\n")
atomic_write_json(out / "arms.json", rows)
print("\n".join(lines))

robots = args.robots.split(",")
fig, axes = plt.subplots(1, len(robots), figsize=(5.5 * len(robots), 3.8), squeeze=False)
for ax, robot in zip(axes[0], robots):
    curve = curves.get((robot, "rls")) or next(c for (rb, _), c in curves.items() if rb == robot)
    for j in range(len(curve[0])):
        ax.semilogy(range(1, len(curve) + 1), [row[j] for row in curve], marker="o", ms=3, label=f"joint {j + 1}")
    ax.axhline(0.01, color="k", lw=0.8, ls=":")
    ax.set_xlabel("repetition (12 s each)")
    ax.set_ylabel("MSE / PD alone")
    ax.set_title(f"{Path(robot).stem}: RLS, per joint")
    ax.legend(fontsize=7, ncol=2)
save_figure(fig, out / "arm_learning.png")
