"""Throughput of the batched plant against the PyBullet plant, side by side in one run.

    python benchmarks/batched_speed.py [--batches 1,10,100,1000,10000,100000] [--dof 3]

Arm-control-steps per second (one 10 ms control period of one arm: 10 physics steps of
1 ms) on one CPU thread, for the PyBullet plant (``PumaPlant.step_list``, the learning
loop's path) and for :class:`felnn.BatchedPlant` at each batch size B, with its C kernel
and its torch path; and on CUDA when a GPU is there (said so when it is not). The
PyBullet plant is timed again between the batch sizes and the ratio uses the median of
its timings, since this machine is shared and noisy.
"""

import argparse
import platform
import statistics
import time

import torch

import felnn


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _pybullet_rate(plant, steps: int) -> float:
    v = [1.0, 2.0, -1.0, 0.5, 0.5, 0.5][: plant.dof]
    plant.reset()
    for _ in range(50):
        plant.step_list(v)
    t0 = time.perf_counter()
    for _ in range(steps):
        plant.step_list(v)
    return steps / (time.perf_counter() - t0)


def _batched_rate(plant, batch: int, native: bool, device: str, budget: float) -> float:
    arms = felnn.BatchedPlant(plant, batch=batch, native=native, device=device)
    v = torch.tensor([1.0, 2.0, -1.0, 0.5, 0.5, 0.5][: plant.dof], dtype=torch.float64, device=device)
    v = v.expand(batch, plant.dof).contiguous()
    arms.step(v)
    steps, t0 = 0, time.perf_counter()
    while steps < 3 or time.perf_counter() - t0 < budget:
        arms.step(v)
        steps += 1
    if device != "cpu":
        torch.cuda.synchronize()
    return batch * steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", default="1,10,100,1000,10000,100000", help="batch sizes B")
    ap.add_argument("--dof", type=int, default=3, choices=(3, 6), help="the PUMA's 3 or 6 joints")
    ap.add_argument("--budget", type=float, default=1.0, help="seconds per measurement")
    args = ap.parse_args()
    torch.set_num_threads(1)
    batches = [int(b) for b in args.batches.split(",")]
    plant = felnn.PumaPlant(dof=args.dof)
    cuda = torch.cuda.is_available()
    print(f"CPU: {_cpu_name()}, one thread; torch {torch.__version__}")
    print(f"CUDA: {torch.cuda.get_device_name(0) if cuda else 'not available on this machine (no GPU): not measured'}")
    print(f"PUMA, {args.dof} joints; arm-control-steps per second (10 physics steps of 1 ms each)\n")
    pybullet = [_pybullet_rate(plant, 3000)]
    rows = []
    for b in batches:
        c = _batched_rate(plant, b, True, "cpu", args.budget)
        t = _batched_rate(plant, b, False, "cpu", args.budget) if b <= 10000 else None
        g = _batched_rate(plant, b, False, "cuda", args.budget) if cuda else None
        pybullet.append(_pybullet_rate(plant, 3000))
        rows.append((b, c, t, g))
    ref = statistics.median(pybullet)
    print(
        f"PyBullet plant: {ref:,.0f} steps/s (median of {len(pybullet)}: {min(pybullet):,.0f} .. {max(pybullet):,.0f})"
    )
    print(
        f"\n| B | C kernel (steps/s) | x PyBullet | torch CPU (steps/s) | x PyBullet |"
        f"{' CUDA (steps/s) | x PyBullet |' if cuda else ''}"
    )
    print(f"|---|---|---|---|---|{'---|---|' if cuda else ''}")
    for b, c, t, g in rows:
        torch_cells = f"{t:,.0f} | {t / ref:.1f}" if t is not None else "– | –"
        cuda_cells = f" {g:,.0f} | {g / ref:.1f} |" if g is not None else ""
        print(f"| {b:,} | {c:,.0f} | {c / ref:.1f} | {torch_cells} |{cuda_cells}")
    plant.close()


if __name__ == "__main__":
    main()
