"""Where each learning rule becomes unstable: a sweep of its step size, batched.

For every rule and setting, 10 repetitions of the training pattern under Exp II and
Exp III gains, each rule's settings as one batch of arms (:func:`felnn.run_sweep`). A run
that diverges stops cleanly (the point's ``stopped``); the table says at which
repetition, and the last joint-2 MSE relative to PD alone otherwise.

    python experiments/stability.py [--out runs/stability] [--repetitions 10]
"""

import argparse
import json
from pathlib import Path

import felnn
from felnn.experiments import ExperimentConfig
from felnn.storage import atomic_write_json, atomic_write_text

#: name -> (rule, swept key, values, fixed settings). The paper's rule is swept with one
#: common tau for all weights (Table 2's are 100-3000 s).
SWEEPS = {
    "paper": ("paper", "tau", [0.3, 1.0, 3.0, 10.0, 30.0], {}),
    "normalized": ("normalized", "normalized.tau", [0.1, 0.3, 1.0, 3.0, 10.0], {}),
    "nlms": ("nlms", "nlms.mu", [0.01, 0.03, 0.1, 0.3, 1.0], {}),
    "rls": ("rls", "rls.forgetting", [0.9, 0.98, 0.995, 0.9995, 0.99995], {}),
    "rls_plain": ("rls", "rls.forgetting", [0.9, 0.98, 0.995], {"rls.regularized": False}),
    "rls_delta": ("rls", "rls.delta", [0.003, 0.03, 0.3, 3.0], {}),
}


def main() -> None:
    # A function under a main guard: the sweep's worker processes import this file.
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="runs/stability")
    ap.add_argument("--repetitions", type=int, default=10)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    train = felnn.training_pattern()
    rows = []
    for condition in ("exp2", "exp3"):
        base = ExperimentConfig.preset(condition)
        with felnn.PumaPlant() as plant:
            pd_mse = felnn.run(plant, None, felnn.PDController(base.kp, base.kd), train, 1).mse[0, 1].item()
        for name, (rule, key, values, fixed) in SWEEPS.items():
            sweep = felnn.SweepConfig(condition, grid={key: values}, out=str(out / f"{condition}-{name}"),
                                      settings={"rule": rule, **fixed, "repetitions": args.repetitions, "test": None})  # fmt: skip
            for point in felnn.run_sweep(sweep)["points"]:
                value = point["point"][key]
                row = {
                    "condition": condition, "rule": rule,
                    "setting": ", ".join(f"{k}={v}" if isinstance(v, bool) else f"{k}={v:g}" for k, v in {key: value, **fixed}.items()),
                    "stable": point["stopped"] is None, "repetitions_done": len(point["curve"]),
                    "last_mse_over_pd": point["curve"][-1][1] / pd_mse if point["stopped"] is None else None,
                    "stopped": point["stopped"],
                }  # fmt: skip
                rows.append(row)
                print(json.dumps(row), flush=True)

    lines = ["| condition | rule | setting | outcome | last MSE / PD |", "|---|---|---|---|---|"]
    for r in rows:
        outcome = "stable" if r["stable"] else f"stopped in repetition {r['repetitions_done'] + 1}"
        last = "-" if r["last_mse_over_pd"] is None else f"{r['last_mse_over_pd']:.3g}"
        lines.append(f"| {r['condition']} | {r['rule']} | {r['setting']} | {outcome} | {last} |")
    atomic_write_text(out / "stability.md", "\n".join(lines) + "\n")
    atomic_write_json(out / "stability.json", rows)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
