"""How ``felnn.exciting_pattern`` was found: a random search over multisines that
minimizes the condition number of the RMS-normalized regressor Gram matrix of the
plant's basis, subject to the joint limits and a peak feedforward voltage.

- 3 DOF (Table 1): 4 harmonics, 6 s, peak feedforward 7 V.
- 6 DOF (the 160 merged generated subsystems, ``PumaPlant(dof=6).basis()``): 5
  harmonics, 12 s, amplitudes falling as 1/h and scaled to RMS speeds of 0.7 rad/s
  (joints 1-3) and 1.0-1.2 rad/s (wrist), peak feedforward 8 V.

The plant's inverse dynamics is read here only to keep the design within the motors'
voltage range; the learner never sees it.

    python experiments/design_exciting.py [--dof 3|6] [--iterations 400] [--seed 1]
"""

import argparse
import math
import random

import torch

import felnn
from felnn.trajectory import rms_scaled_amplitudes

ap = argparse.ArgumentParser()
ap.add_argument("--dof", type=int, default=3, choices=(3, 6))
ap.add_argument("--iterations", type=int, default=None, help="default: 400 (3 DOF), 1000 (6 DOF)")
ap.add_argument("--seed", type=int, default=1)
args = ap.parse_args()
iterations = args.iterations or (400 if args.dof == 3 else 1000)
plant = felnn.PumaPlant(dof=args.dof)
basis = plant.basis()


def condition_numbers(traj):
    out = []
    for f in basis(traj.q, traj.qd, traj.qdd):
        z = f / f.square().mean(0).sqrt()
        eig = torch.linalg.eigvalsh(z.T @ z / len(z))
        out.append((eig[-1] / eig[0]).item())
    return out


def candidate_3dof():
    amps, phases = [], []
    for scale in (1.0, 0.9, 1.1):
        amps.append([scale * random.uniform(0.3, 1.0) / (h + 1) ** random.uniform(0.7, 1.5) for h in range(4)])
        phases.append([random.uniform(0, 2 * math.pi) for _ in range(4)])
    return (0.0, 0.6, 0.9), amps, phases, 6.0, 7.0


def candidate_6dof():
    period, harmonics = 12.0, 5
    centre = [c + random.uniform(-0.1, 0.1) for c in (0.0, 0.6, 0.9, 0.0, 0.4, 0.0)]
    amps, phases = [], []
    for rms_speed in (0.7, 0.7, 0.7, 1.0, 1.0, 1.2):
        raw = [random.uniform(0.5, 1.5) / (h + 1) for h in range(harmonics)]
        amps.append(rms_scaled_amplitudes(raw, rms_speed, period))
        phases.append([random.uniform(0, 2 * math.pi) for _ in range(harmonics)])
    return centre, amps, phases, period, 8.0


if args.dof == 3:
    print("training pattern:", [f"{c:.3g}" for c in condition_numbers(felnn.training_pattern())])
print("exciting pattern:", [f"{c:.3g}" for c in condition_numbers(felnn.exciting_pattern(dof=args.dof))])
random.seed(args.seed)
limits = plant.params.limits_for(args.dof)
best = None
for it in range(iterations):
    centre, amps, phases, period, peak = candidate_3dof() if args.dof == 3 else candidate_6dof()
    traj = felnn.multisine(centre, amps, phases, period, period, 0.01)
    if args.dof == 3 and (traj.q.abs().amax(0) > 2.4).any():  # the 3-DOF search's margin
        continue
    try:
        traj.check_limits(limits if args.dof == 6 else [(-math.inf, math.inf)] * 3)
    except ValueError:
        continue
    if plant.inverse_dynamics(traj.q, traj.qd, traj.qdd).abs().max() > peak:
        continue
    conds = condition_numbers(traj)
    if best is None or max(conds) < best[0]:
        best = (max(conds), conds, centre, amps, phases)
        print(it, [f"{c:.3g}" for c in conds])
plant.close()
print("best condition numbers:", [f"{c:.3g}" for c in best[1]])
print("centre:", [round(c, 3) for c in best[2]])
print("amplitudes:", [[round(a, 3) for a in row] for row in best[3]])
print("phases:", [[round(p, 3) for p in row] for row in best[4]])
