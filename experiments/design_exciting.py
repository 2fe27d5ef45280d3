"""How ``felnn.exciting_pattern`` was found: a random search over 4-harmonic
multisines that minimizes the condition number of the RMS-normalized Table-1 regressor
Gram matrix, subject to the joint limits (with margin) and a peak feedforward of 7 V.

The plant's inverse dynamics is read here only to keep the design within the motors'
voltage range; the learner never sees it.

    python experiments/design_exciting.py [--iterations 400] [--seed 1]
"""

import argparse
import math
import random

import torch

import felnn
from felnn.features import table1_features


def condition_numbers(traj):
    out = []
    for f in table1_features(traj.q, traj.qd, traj.qdd):
        z = f / f.square().mean(0).sqrt()
        eig = torch.linalg.eigvalsh(z.T @ z / len(z))
        out.append((eig[-1] / eig[0]).item())
    return out


ap = argparse.ArgumentParser()
ap.add_argument("--iterations", type=int, default=400)
ap.add_argument("--seed", type=int, default=1)
args = ap.parse_args()

print("training pattern:", [f"{c:.3g}" for c in condition_numbers(felnn.training_pattern())])
print("exciting pattern:", [f"{c:.3g}" for c in condition_numbers(felnn.exciting_pattern())])
random.seed(args.seed)
plant = felnn.PumaPlant()
best = None
for it in range(args.iterations):
    amps, phases = [], []
    for scale in (1.0, 0.9, 1.1):
        amps.append([scale * random.uniform(0.3, 1.0) / (h + 1) ** random.uniform(0.7, 1.5) for h in range(4)])
        phases.append([random.uniform(0, 2 * math.pi) for _ in range(4)])
    traj = felnn.multisine((0.0, 0.6, 0.9), amps, phases, 6.0, 6.0, 0.01)
    if (traj.q.abs().amax(0) > 2.4).any():
        continue
    if plant.inverse_dynamics(traj.q, traj.qd, traj.qdd).abs().max() > 7.0:
        continue
    conds = condition_numbers(traj)
    if best is None or max(conds) < best[0]:
        best = (max(conds), conds, amps, phases)
        print(it, [f"{c:.3g}" for c in conds])
plant.close()
print("best condition numbers:", [f"{c:.3g}" for c in best[1]])
print("amplitudes:", [[round(a, 3) for a in row] for row in best[2]])
print("phases:", [[round(p, 3) for p in row] for row in best[3]])
