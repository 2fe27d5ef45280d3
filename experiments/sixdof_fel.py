"""FEL on the full 6-DOF arm with the generated symbolic basis.

The training movement moves all six joints (6 s multisine); the test movement is a
different one about twice as fast. With about 160 subsystems the paper's raw time
constants are impractical, so each subsystem is normalized by its RMS size over the
desired training trajectory (the paper's Exp II proposal) and one tau is used; NLMS
and RLS over the same normalized subsystems are run for comparison. The normalized
rule's tau must grow with the number of subsystems per joint (up to 38 here, against
17 in Table 1): the 3-DOF default of 3 s makes joints 1-2 worse, 10 s does not.

``--train exciting`` trains on ``felnn.exciting_pattern(dof=6)`` instead (12 s, designed
for persistent excitation of the 160 subsystems; 15 repetitions give the same 3
simulated minutes as 30 of the 6 s movement).

``--basis compact`` learns over the paper's form instead (915 subsystems, up to 285 per
joint; ``felnn.symbolic_basis(chain)``), the setting of the paper's future work.

    python experiments/sixdof_fel.py [--repetitions 30] [--rules normalized,nlms,rls]
        [--train default|exciting] [--basis merged|compact] [--rule-tau 10] [--rls-delta 0.03]
        [--out runs/sixdof]
"""

import argparse
import json
from pathlib import Path

import torch

import felnn
from felnn.experiments import ExperimentConfig
from felnn.figures import plt, save_figure
from felnn.plant import symbolic_true_weights
from felnn.plant.chain import puma260_chain
from felnn.storage import atomic_write_json, atomic_write_text

ap = argparse.ArgumentParser()
ap.add_argument("--repetitions", type=int, default=30)
ap.add_argument("--rules", default="normalized,nlms,rls")
ap.add_argument("--rule-tau", type=float, default=10.0, help="tau of the normalized rule (s); 3 s diverges here")
ap.add_argument("--rls-delta", type=float, default=0.03, help="RLS prior variance (0.003 for --basis compact)")
ap.add_argument("--train", default="default", choices=("default", "exciting"),
                help="default: the 6 s multisine below; exciting: felnn.exciting_pattern(dof=6)")  # fmt: skip
ap.add_argument("--basis", default="merged", choices=("merged", "compact"),
                help="merged: PumaPlant(dof=6).basis() (160); compact: the paper's form (915)")  # fmt: skip
ap.add_argument("--out", default="runs/sixdof")
args = ap.parse_args()
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)
torch.set_num_threads(1)

centre = (0.0, 0.6, 0.9, 0.0, 0.4, 0.0)
train = felnn.multisine(
    centre,
    amplitudes=((0.6, 0.3, 0.15), (0.5, 0.25, 0.12), (0.5, 0.25, 0.1), (0.8, 0.3, 0.2), (0.6, 0.3, 0.1), (0.9, 0.4, 0.2)),
    phases=((0.0, 1.3, 2.1), (0.4, 2.0, 0.7), (1.1, 0.2, 2.8), (2.2, 0.9, 1.7), (0.6, 2.4, 0.3), (1.5, 0.1, 2.6)),
    period=6.0, duration=6.0, dt=0.01,
)  # fmt: skip
test = felnn.multisine(
    (0.3, 0.5, 1.0, 0.2, 0.3, -0.2),
    amplitudes=((0.7, 0.25), (0.5, 0.25), (0.5, 0.25), (0.7, 0.3), (0.5, 0.2), (0.8, 0.3)),
    phases=((2.0, 0.5), (1.5, 0.3), (0.3, 1.7), (1.0, 2.2), (2.5, 0.4), (0.7, 1.9)),
    period=3.0, duration=6.0, dt=0.01,
)  # fmt: skip
if args.train == "exciting":
    train = felnn.exciting_pattern(dof=6)
plant = felnn.PumaPlant(dof=6)
train.check_limits(plant.params.limits_for(6))
test.check_limits(plant.params.limits_for(6))
pd = felnn.PDController(60.0, 1.2, n_joints=6)
if args.basis == "merged":
    basis = plant.basis()
else:
    basis = felnn.symbolic_basis(
        puma260_chain(plant.params, dof=6), gravity=plant.params.gravity,
        sign_width=plant.params.coulomb_width,
    )  # fmt: skip


def evaluate(model, traj):
    """MSE per joint (rad^2) of the second of two passes; inf where a pass diverged."""
    with felnn.PumaPlant(dof=6) as p:
        h = felnn.run(p, model, pd, traj, 2, keep_traces=())
    return h.mse[-1] if h.stopped is None else torch.full((6,), float("inf"))


results = {"train": args.train, "train_seconds": len(train) * train.dt, "basis": args.basis, "counts": basis.counts(), "pd_train_mse": evaluate(None, train).tolist(),
           "pd_test_mse": evaluate(None, test).tolist(), "rules": {}}  # fmt: skip
fig, ax = plt.subplots(figsize=(7, 4))
for rule in args.rules.split(","):
    model = felnn.BasisInverseDynamics(basis)
    config = ExperimentConfig(rule=rule, normalized={"tau": args.rule_tau}, rls={"delta": args.rls_delta})
    opt = felnn.make_learning_rule(config, model, train)
    with felnn.PumaPlant(dof=6) as p:
        h = felnn.run(p, model, pd, train, args.repetitions, opt, keep_traces=())
        truth = (
            p.true_weights()
            if args.basis == "merged"
            else symbolic_true_weights(basis, p.chain, p.params.motors_for(6))
        )
    after_test = evaluate(model, test)
    pd_train = torch.tensor(results["pd_train_mse"])
    diverged = torch.full((6,), float("inf"))  # a run that stopped in its first repetition
    first, last = (h.mse[0], h.mse[-1]) if len(h) else (diverged, diverged)
    res = {
        "stopped": h.stopped,
        "mse_first": first.tolist(),
        "mse_last": last.tolist(),
        "ratio_to_pd": (pd_train / last).tolist(),
        "test_mse_after": after_test.tolist(),
        "test_ratio_to_pd": (torch.tensor(results["pd_test_mse"]) / after_test).tolist(),
        "weight_rel_error": [((w.detach() - t).norm() / t.norm()).item() for w, t in zip(model.weights, truth)],
        "curve_mean_over_joints": (h.mse / pd_train).mean(1).tolist(),
    }
    results["rules"][rule] = res
    ax.plot(range(1, len(h) + 1), res["curve_mean_over_joints"], label=rule)
    print(rule, json.dumps({k: v for k, v in res.items() if k != "curve_mean_over_joints"}), flush=True)
ax.set_yscale("log")
ax.set_xlabel(f"repetition ({len(train) * train.dt:g} s each)")
ax.set_ylabel("MSE / PD alone, mean over the 6 joints")
ax.set_title(f"6-DOF FEL, {sum(basis.sizes)} generated subsystems")
ax.legend()
save_figure(fig, out / "sixdof_learning.png")
atomic_write_json(out / "results.json", results)

lines = ["| joint | PD MSE (rad²) | " + " | ".join(f"{r}: MSE after / ratio | {r}: test ratio" for r in results["rules"]) + " |",
         "|---|---|" + "---|---|" * len(results["rules"])]  # fmt: skip
for j in range(6):
    cells = []
    for r in results["rules"].values():
        cells.append(f"{r['mse_last'][j]:.3g} / {r['ratio_to_pd'][j]:.0f}x | {r['test_ratio_to_pd'][j]:.0f}x")
    lines.append(f"| {j + 1} | {results['pd_train_mse'][j]:.3g} | " + " | ".join(cells) + " |")
atomic_write_text(out / "sixdof.md", "\n".join(lines) + "\n")
print("\n".join(lines))
