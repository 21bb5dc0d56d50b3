"""Plot a run's loss curves (train / validation) from RUN_DIR/log.jsonl.

    python benchmarks/plot_training.py runs/edge --out docs/edge_training.png
"""
import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("run", type=Path)
ap.add_argument("--out", type=Path, required=True)
a = ap.parse_args()
log = [json.loads(x) for x in (a.run / "log.jsonl").read_text().splitlines()]
step = [r["step"] for r in log]
fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
ax[0].plot(step, [r["train_loss"] for r in log], label="train (batch)")
ax[0].plot(step, [r["val_loss"] for r in log], label="validation (fixed windows)")
ax[0].set_xlabel("step")
ax[0].set_ylabel("total loss")
ax[0].set_yscale("log")
ax[0].legend()
for k in ("simple", "6d", "tran"):
    ax[1].plot(step, [r[f"train_{k}"] for r in log], label=k)
ax[1].set_xlabel("step")
ax[1].set_yscale("log")
ax[1].set_title("train loss terms")
ax[1].legend()
fig.tight_layout()
a.out.parent.mkdir(parents=True, exist_ok=True)
fig.savefig(a.out, dpi=90)
print(f"wrote {a.out} ({len(log)} points, last step {step[-1]})")
