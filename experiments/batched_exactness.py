"""How exactly the batched plant reproduces the PyBullet plant.

    python experiments/batched_exactness.py [--repetitions 300]

1. One control period (10 physics steps) from random states and voltages, 3 and 6 DOF,
   payloads 0 to 2 kg: the largest relative error of q and qd of the batched plant (C
   kernel and torch path) against PyBullet, and of both against an independent
   integration (the Newton-Euler forward dynamics with semi-implicit Euler).
2. The joint-2 MSE curve of a full Exp II run (basis model; the paper's rule with Table
   2's time constants, and RLS) on the batched plant against the same run on PyBullet:
   the largest relative difference over the repetitions.
"""

import argparse

import torch

import felnn
from felnn.builders import make_learning_rule, make_trajectory
from felnn.config import ExperimentConfig


def rel(a, b) -> float:
    return ((a - b).abs().max() / b.abs().max()).item()


def one_period(dof: int, native: bool, gen) -> dict:
    plant = felnn.PumaPlant(dof=dof)
    payloads = torch.tensor([0.0, 0.315, 1.0, 2.0] * 4, dtype=torch.float64)
    b = len(payloads)
    arms = felnn.BatchedPlant(plant, batch=b, payload=payloads, native=native)
    lo = torch.tensor([max(x, -2.5) for x, _ in plant.limits], dtype=torch.float64)
    hi = torch.tensor([min(x, 2.5) for _, x in plant.limits], dtype=torch.float64)
    q0 = lo + (hi - lo) * torch.rand(b, dof, generator=gen, dtype=torch.float64)
    qd0 = torch.randn(b, dof, generator=gen, dtype=torch.float64)
    v = 16 * torch.rand(b, dof, generator=gen, dtype=torch.float64) - 8
    arms.reset(q0, qd0)
    arms.step(v)
    qb, qdb = arms.state()
    worst = {"vs PyBullet": 0.0, "vs Newton-Euler": 0.0, "PyBullet vs Newton-Euler": 0.0}
    for i in range(b):
        plant.attach_payload(payloads[i].item())
        plant.reset(q0[i], qd0[i])
        plant.step(v[i])
        q, qd = plant.state()
        vs = plant.last_voltage
        qe, qde = q0[i].clone(), qd0[i].clone()
        for _ in range(10):
            qde = qde + plant.physics_dt * plant.forward_dynamics(qe, qde, vs)
            qe = qe + plant.physics_dt * qde
        worst["vs PyBullet"] = max(worst["vs PyBullet"], rel(qb[i], q), rel(qdb[i], qd))
        worst["vs Newton-Euler"] = max(worst["vs Newton-Euler"], rel(qb[i], qe), rel(qdb[i], qde))
        worst["PyBullet vs Newton-Euler"] = max(worst["PyBullet vs Newton-Euler"], rel(q, qe), rel(qd, qde))
    plant.close()
    return worst


def full_run(rule: str, repetitions: int) -> float:
    cfg = ExperimentConfig.preset("exp2", rule=rule, **({} if rule == "paper" else {"tau": 1000.0}))
    plant = felnn.PumaPlant()
    train = make_trajectory("training", cfg, plant)
    model = felnn.BasisInverseDynamics()
    single = felnn.run(plant, model, felnn.PDController(cfg.kp, cfg.kd), train, repetitions,
                       make_learning_rule(cfg, model, train), keep_traces=())  # fmt: skip
    batched_model = felnn.BasisInverseDynamics(batch=1)
    batched = felnn.run(felnn.BatchedPlant(plant, batch=1), batched_model,
                        felnn.BatchedPDController(cfg.kp, cfg.kd, cfg.control_dt, 3, 1), train, repetitions,
                        make_learning_rule(cfg, batched_model, train))  # fmt: skip
    plant.close()
    a, b = batched.mse[:, 0, 1], single.mse[:, 1]
    return ((a - b).abs() / b).max().item()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repetitions", type=int, default=300)
    args = ap.parse_args()
    gen = torch.Generator().manual_seed(0)
    print("one control period, 16 arms, payloads 0 / 0.315 / 1 / 2 kg: largest relative error of q and qd")
    print("| DOF | path | batched vs PyBullet | batched vs Newton-Euler | PyBullet vs Newton-Euler |")
    print("|---|---|---|---|---|")
    for dof in (3, 6):
        for native in (True, False):
            w = one_period(dof, native, gen)
            print(f"| {dof} | {'C kernel' if native else 'torch'} | {w['vs PyBullet']:.1e} | {w['vs Newton-Euler']:.1e} "
                  f"| {w['PyBullet vs Newton-Euler']:.1e} |")  # fmt: skip
    print(f"\nExp II, {args.repetitions} repetitions: largest relative difference of the joint-2 MSE curve")
    for rule in ("paper", "rls"):
        print(f"  {rule}: {full_run(rule, args.repetitions):.1e}")


if __name__ == "__main__":
    main()
