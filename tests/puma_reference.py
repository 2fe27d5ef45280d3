"""The PUMA plant's fingerprint: bit patterns of stepped states and of short FEL runs.

``tests/data/puma_reference.json`` holds the fingerprint of the PUMA plant whose runs
gave the published Exp I-IV, ablation and 6-DOF numbers; ``test_plant.py`` checks that
the plant of today reproduces it bit for bit. Regenerate it only for a deliberate change
of the PUMA's dynamics, and then re-measure every PUMA number in the docs:

    python tests/puma_reference.py --write
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import platform
from pathlib import Path

import numpy as np
import torch

import felnn

REFERENCE = Path(__file__).parent / "data" / "puma_reference.json"


def _bits(tensors) -> str:
    h = hashlib.sha256()
    for t in tensors:
        h.update(torch.as_tensor(t, dtype=torch.float64).contiguous().numpy().tobytes())
    return h.hexdigest()


def _stepped(dof: int, steps: int, payload_at: int, **plant_kwargs) -> dict:
    with felnn.PumaPlant(dof=dof, **plant_kwargs) as plant:
        q0 = [0.3 * math.sin(1.0 + j) for j in range(dof)]
        plant.reset(q0, [0.1 * j for j in range(dof)])
        out = []
        for k in range(steps):
            if k == payload_at:
                plant.attach_payload()
            v = [6.0 * math.sin(0.05 * k * (j + 1) + j) for j in range(dof)]
            out.append(plant.step(v))
        q, qd = plant.state()
        return {"q_bits": _bits(out), "final": [*q.tolist(), *qd.tolist()], "time": plant.time}


def _learned(rule: str, repetitions: int) -> dict:
    with felnn.PumaPlant() as plant:
        model = felnn.BasisInverseDynamics()
        if rule == "paper":
            opt = felnn.FELOptimizer(model.parameters(), tau=20.0)
        else:
            opt = felnn.RLSOptimizer(model.parameters())
        h = felnn.run(plant, model, felnn.PDController(60, 1.2), felnn.training_pattern(), repetitions, opt)
        return {"mse": h.mse.tolist(), "weight_bits": _bits([w.detach() for w in model.weights])}


def machine() -> dict:
    """What the last bits may depend on besides felnn: the CPU (BLAS and LAPACK pick
    their kernels by it) and the numeric libraries."""
    flags, model = "", ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and not model:
                model = line.split(":", 1)[1].strip()
            if line.startswith("flags") and not flags:
                flags = line.split(":", 1)[1]
    except OSError:
        pass
    simd = [f for f in ("avx512f", "avx2", "fma") if f in flags.split()]
    return {"arch": platform.machine(), "cpu": model, "simd": simd, "numpy": np.__version__, "torch": torch.__version__}


def fingerprint() -> dict:
    """The numbers the stored reference holds, computed by the plant of today."""
    return {
        "dof3": _stepped(3, 300, 150),
        "dof3_encoder": _stepped(3, 60, 1000, encoder_resolution=1e-4),
        "dof6": _stepped(6, 120, 60),
        "fel_paper": _learned("paper", 3),
        "fel_rls": _learned("rls", 2),
    }


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help="overwrite the stored reference")
    args = parser.parse_args()
    fp = fingerprint()
    if args.write:
        REFERENCE.parent.mkdir(parents=True, exist_ok=True)
        REFERENCE.write_text(json.dumps({**fp, "machine": machine()}, indent=1) + "\n")
        print(f"wrote {REFERENCE}")
    else:
        stored = json.loads(REFERENCE.read_text())
        stored.pop("machine", None)
        print("matches" if fp == stored else "DIFFERS")
