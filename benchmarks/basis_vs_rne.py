"""The paper's computational claim on today's hardware: the generated 6-DOF subsystem
basis against recursive Newton-Euler, per state, single-call and batched.

Paper (1988): the basis took 0.08 s per evaluation against RNE's 0.04 s, with the
argument that the basis would win on parallel hardware. Here, in one run:

- the generated basis in torch (subsystems, then V = Phi . W), batched, in two forms:
  the plant's learner basis (proportional terms merged within a kind) and the paper's
  form (``merge="compact"``, the one to set against its 942 subsystems); and the
  merged basis through ``torch.compile`` (``compiled_features``: Phi as one fused
  kernel; ``compiled_voltages``: V = Phi . W fused, Phi never stored), whose compile
  time (about a minute per function and dtype on 2 cores) is printed, not timed;
- PyBullet ``calculateInverseDynamics`` in a loop;
- a batched torch RNE (``felnn.plant.rne``);
- pinocchio's RNEA in a loop, when ``pinocchio`` is installed (``pip install pin``).

Each is timed at 1, 1k and 100k states (the loops at up to 10k and reported per
state), float64 and float32 where it applies, on CPU and on CUDA when present. Times
are the best of several repeats; ratios are to pinocchio, or to PyBullet without it.

    python benchmarks/basis_vs_rne.py [--sizes 1,1000,100000] [--threads N] [--device cpu|cuda|all]
        [--no-compile]
"""

import argparse
import platform
import time

import torch

from felnn.plant import PumaPlant, symbolic_true_weights
from felnn.plant.chain import puma260_chain
from felnn.plant.rne import rne
from felnn.storage import atomic_write_json
from felnn.symbolic import symbolic_basis

ap = argparse.ArgumentParser()
ap.add_argument("--sizes", default="1,1000,100000")
ap.add_argument("--loop-cap", type=int, default=10000, help="most states for the per-state loops")
ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
ap.add_argument("--device", default="all", choices=("cpu", "cuda", "all"))
ap.add_argument("--json", default=None, help="also write the rows here")
ap.add_argument("--no-compile", action="store_true", help="skip the torch.compile rows")
args = ap.parse_args()
if args.threads:
    torch.set_num_threads(args.threads)
sizes = [int(s) for s in args.sizes.split(",")]
devices = ["cpu"] if args.device == "cpu" or not torch.cuda.is_available() else ["cpu", "cuda"]
if args.device == "cuda":
    devices = ["cuda"]

plant = PumaPlant(dof=6)
chain = puma260_chain(plant.params, dof=6)
gravity = plant.params.gravity
paper_form = symbolic_basis(chain, gravity=gravity, sign_width=plant.params.coulomb_width)
bases = {
    f"generated basis, {sum(plant.basis().sizes)} merged (torch)": (plant.basis(), plant.true_weights()),
    f"generated basis, {sum(paper_form.sizes)} paper form (torch)": (
        paper_form,
        symbolic_true_weights(paper_form, chain, plant.params.motors_for(6)),
    ),
}


def states(n, dtype, device):
    g = torch.Generator().manual_seed(0)
    q = (torch.rand(n, 6, generator=g, dtype=torch.float64) * 2 - 1) * 2
    qd = torch.randn(n, 6, generator=g, dtype=torch.float64) * 2
    qdd = torch.randn(n, 6, generator=g, dtype=torch.float64) * 5
    return tuple(x.to(dtype=dtype, device=device) for x in (q, qd, qdd))


def best_time(fn, device, repeats):
    fn()  # warm-up (and CUDA kernel selection)
    best = float("inf")
    for _ in range(repeats):
        if device == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if device == "cuda":
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t0)
    return best


rows = []
compile_seconds = {}
merged, merged_weights = next(iter(bases.values()))
merged_features, merged_voltages = merged.compiled_features(), merged.compiled_voltages()


def record(method, device, dtype, n, seconds, states_timed):
    rows.append({"method": method, "device": device, "dtype": str(dtype).replace("torch.", ""), "states": n,
                 "us_per_state": 1e6 * seconds / states_timed, "call_ms": 1e3 * seconds})  # fmt: skip


for device in devices:
    for dtype in (torch.float64, torch.float32):
        for n in sizes:
            q, qd, qdd = states(n, dtype, device)
            repeats = 20 if n <= 1000 else 3
            for name, (basis, weights64) in bases.items():
                w = [x.to(dtype=dtype, device=device) for x in weights64]

                def basis_call(q=q, qd=qd, qdd=qdd, w=w, basis=basis):
                    return torch.stack([f @ wj for f, wj in zip(basis(q, qd, qdd), w, strict=True)], -1)

                with torch.no_grad():
                    record(name, device, dtype, n, best_time(basis_call, device, repeats), n)

            if not args.no_compile:
                w = [x.to(dtype=dtype, device=device) for x in merged_weights]
                fused = {
                    "merged basis, compiled Phi, then Phi . W": lambda q=q, qd=qd, qdd=qdd, w=w: torch.stack(
                        [f @ wj for f, wj in zip(merged_features(q, qd, qdd), w, strict=True)], -1
                    ),
                    "merged basis, compiled V = Phi . W fused": lambda q=q, qd=qd, qdd=qdd, w=w: merged_voltages(
                        q, qd, qdd, w
                    ),
                }
                for name, fn in fused.items():
                    key = (name, device, dtype)
                    if key not in compile_seconds:
                        t0 = time.perf_counter()
                        with torch.no_grad():
                            fn()
                        compile_seconds[key] = time.perf_counter() - t0
                    with torch.no_grad():
                        record(name + " (torch)", device, dtype, n, best_time(fn, device, repeats), n)

            def rne_call(q=q, qd=qd, qdd=qdd):
                return rne(chain, q, qd, qdd, gravity)

            with torch.no_grad():
                record("Newton-Euler (torch, batched)", device, dtype, n, best_time(rne_call, device, repeats), n)

# The per-state loops: float64 on the CPU only.
loop_sizes = sorted({min(n, args.loop_cap) for n in sizes})
bias = plant.simulator.bias
for n in loop_sizes:
    q, qd, qdd = (x.tolist() for x in states(n, torch.float64, "cpu"))

    def bullet_loop(q=q, qd=qd, qdd=qdd):
        for a, b, c in zip(q, qd, qdd, strict=True):
            bias(a, b, c)

    record("PyBullet calculateInverseDynamics (loop)", "cpu", torch.float64, n,
           best_time(bullet_loop, "cpu", 5 if n <= 1000 else 2), n)  # fmt: skip

try:
    import numpy as np
    import pinocchio as pin

    from felnn.plant.urdf import chain_to_urdf

    model = pin.buildModelFromXML(chain_to_urdf(chain, limits=plant.params.limits_for(6)))
    data = model.createData()
    for n in loop_sizes:
        q, qd, qdd = (x.numpy() for x in states(n, torch.float64, "cpu"))
        qs, vs, accs = [np.ascontiguousarray(x) for x in q], [np.ascontiguousarray(x) for x in qd], [
            np.ascontiguousarray(x) for x in qdd]  # fmt: skip

        def pin_loop(qs=qs, vs=vs, accs=accs):
            for a, b, c in zip(qs, vs, accs, strict=True):
                pin.rnea(model, data, a, b, c)

        record("pinocchio RNEA (loop)", "cpu", torch.float64, n, best_time(pin_loop, "cpu", 5 if n <= 1000 else 2), n)
    reference = "pinocchio RNEA (loop)"
    pin_version = pin.__version__
except ImportError:
    reference = "PyBullet calculateInverseDynamics (loop)"
    pin_version = None


def ref_time(n):
    cands = [r for r in rows if r["method"] == reference]
    exact = [r for r in cands if r["states"] == n]
    return (exact or [max(cands, key=lambda r: r["states"])])[0]["us_per_state"]


cpu = platform.processor() or platform.machine()
print(f"# basis vs RNE, 6-DOF PUMA; torch {torch.__version__}, "
      f"{torch.get_num_threads()} CPU threads, devices {devices}"
      + (f" ({torch.cuda.get_device_name(0)})" if "cuda" in devices else "")
      + f"; CPU {cpu}; pinocchio {pin_version or 'not installed'}")  # fmt: skip
print(f"# ratio = time per state / {reference} at the same number of states (or its largest)")
for (name, device, dtype), sec in compile_seconds.items():
    print(f"# torch.compile of '{name}' on {device}, {str(dtype).replace('torch.', '')}: {sec:.0f} s (first call)")
print("| method | device | dtype | states | us per state | call (ms) | ratio |")
print("|---|---|---|---|---|---|---|")
for r in rows:
    ratio = r["us_per_state"] / ref_time(r["states"])
    print(f"| {r['method']} | {r['device']} | {r['dtype']} | {r['states']} | {r['us_per_state']:.3g} "
          f"| {r['call_ms']:.3g} | {ratio:.3g} |")  # fmt: skip
if args.json:
    atomic_write_json(args.json, {"reference": reference, "rows": rows, "devices": devices})
plant.close()
