"""The MLP under FEL: width, time constant, per-layer time constants, input
scaling and Adam, each for 100 repetitions of the training pattern under Exp II gains.
Prints joint-2 MSE relative to PD alone after 10, 50 and 100 repetitions, and the
test-pattern ratio of the frozen model.

    python experiments/mlp_sweep.py [--repetitions 100] [--gains 60,1.2] [--out runs/mlp_sweep]
"""

import argparse
import json
from pathlib import Path

import torch

import felnn
from felnn.experiments import ExperimentConfig, evaluate
from felnn.storage import atomic_write_text

#: name -> (MLP keyword arguments, optimizer factory)
VARIANTS = {
    "h64 tau10 (default)": ({}, lambda m: felnn.FELOptimizer(m.parameters(), tau=10.0)),
    "h16 tau10": ({"hidden": 16}, lambda m: felnn.FELOptimizer(m.parameters(), tau=10.0)),
    "h256 tau10": ({"hidden": 256}, lambda m: felnn.FELOptimizer(m.parameters(), tau=10.0)),
    "h64 tau3": ({}, lambda m: felnn.FELOptimizer(m.parameters(), tau=3.0)),
    "h64 tau30": ({}, lambda m: felnn.FELOptimizer(m.parameters(), tau=30.0)),
    "h64 hidden tau100, output tau3": (
        {},
        lambda m: felnn.FELOptimizer(
            [{"params": m.hidden.parameters(), "tau": 100.0}, {"params": m.output.parameters(), "tau": 3.0}]
        ),
    ),
    "h64 raw inputs": ({"encoding": "raw"}, lambda m: felnn.FELOptimizer(m.parameters(), tau=10.0)),
    "h64 unscaled velocities": (
        {"velocity_scale": 1.0, "acceleration_scale": 1.0},
        lambda m: felnn.FELOptimizer(m.parameters(), tau=10.0),
    ),
    "h64 adam 3e-4": ({}, lambda m: torch.optim.Adam(m.parameters(), lr=3e-4)),
    "h64 adam 1e-3": ({}, lambda m: torch.optim.Adam(m.parameters(), lr=1e-3)),
}

ap = argparse.ArgumentParser()
ap.add_argument("--repetitions", type=int, default=100)
ap.add_argument("--gains", default="60,1.2")
ap.add_argument("--out", default="runs/mlp_sweep")
args = ap.parse_args()
kp, kd = (float(x) for x in args.gains.split(","))
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)
torch.set_num_threads(1)

train, test = felnn.training_pattern(), felnn.test_pattern()
config = ExperimentConfig(kp=kp, kd=kd)
pd_train = evaluate(None, train, config).mse[0, 1].item()
pd_test = evaluate(None, test, config).mse[0, 1].item()
marks = sorted({m for m in (10, 50, args.repetitions) if m <= args.repetitions})
rows = []
for name, (kwargs, make_opt) in VARIANTS.items():
    torch.manual_seed(0)
    model = felnn.MLPInverseDynamics(**kwargs)
    opt = make_opt(model)
    with felnn.PumaPlant() as plant:
        h = felnn.run(plant, model, felnn.PDController(kp, kd), train, args.repetitions, opt, keep_traces=())
    rel = (h.mse[:, 1] / pd_train).tolist()
    row = {"variant": name, "stopped": h.stopped, **{f"rep{m}": rel[m - 1] for m in marks if m <= len(rel)}}
    if h.stopped is None:
        row["test"] = evaluate(model, test, config).mse[0, 1].item() / pd_test
    rows.append(row)
    print(json.dumps(row), flush=True)

head = " | ".join(f"after {m}" for m in marks)
lines = [f"| variant | {head} | test pattern |", "|---|" + "---|" * (len(marks) + 1)]
for r in rows:
    cells = " | ".join(f"{r[f'rep{m}']:.3g}" if f"rep{m}" in r else "-" for m in marks)
    test_cell = f"{r['test']:.3g}" if "test" in r else f"stopped: {r['stopped']}"
    lines.append(f"| {r['variant']} | {cells} | {test_cell} |")
atomic_write_text(out / f"mlp_sweep_kp{kp:g}.md", "\n".join(lines) + "\n")
print("\n".join(lines))
