"""PD control alone on the training pattern at the paper's two gain sets (the
calibration): RMS error per joint and a desired-vs-realized plot like Fig. 8a.

    python experiments/pd_baseline.py [--out runs/pd_baseline]
"""

import argparse
from pathlib import Path

import felnn
from felnn.figures import trajectory_figure
from felnn.storage import atomic_write_json

ap = argparse.ArgumentParser()
ap.add_argument("--out", default="runs/pd_baseline")
args = ap.parse_args()
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)

traj = felnn.training_pattern()
results = {}
traces = {}
for kp, kd in ((60.0, 1.2), (20.0, 0.4)):
    plant = felnn.PumaPlant()
    hist = felnn.run(plant, None, felnn.PDController(kp, kd), traj, 2, keep_traces=(1,))
    plant.close()
    tr = hist.traces[1]
    err = tr["q_desired"] - tr["q"]
    overshoot = (tr["q"].max(0).values - tr["q_desired"].max(0).values).clamp(min=0)
    key = f"kp{kp:g}_kd{kd:g}"
    results[key] = {
        "rms_error_rad": hist.mse[1].sqrt().tolist(),
        "max_abs_error_rad": err.abs().max(0).values.tolist(),
        "overshoot_above_desired_peak_rad": overshoot.tolist(),
        "max_abs_voltage": tr["v"].abs().max(0).values.tolist(),
        "stable": hist.stopped is None,
    }
    traces[key] = tr
    print(f"Kp={kp:g} Kd={kd:g}: RMS error per joint (rad) = {[round(x, 4) for x in results[key]['rms_error_rad']]}")
trajectory_figure(
    traces["kp60_kd1.2"],
    traces["kp20_kd0.4"],
    "PD only, training pattern (Fig. 8a)",
    out / "pd_baseline.png",
    labels=("(a) Kp = 60, Kd = 1.2", "(b) Kp = 20, Kd = 0.4"),
)
atomic_write_json(out / "results.json", results)
print(f"wrote {out / 'pd_baseline.png'} and {out / 'results.json'}")
