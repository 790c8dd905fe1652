"""python experiments/results/mask_h100b/epoch_run.py RUN STEP OUT: a copy of the `train-mask` folder RUN
whose network is the one trained up to checkpoint STEP (that checkpoint's current params, not the
best epoch's it also holds), so `mask_iou.py --run OUT` scores that epoch. Made k4allmass13_last:
`epoch_run.py /tmp/runs/k4allmass13 1703 /tmp/runs/k4allmass13_last` (step 1703 = epoch 13 of 131 steps)."""
import shutil
import sys

from palletjax import checkpoint
from palletjax.mask_model import restore_training

run, step, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
_, state, saved = restore_training(run, step)
state["best_params"] = state["params"]
saved["best_epoch"] = saved["epoch"]
checkpoint.save(out, step, state, saved)
shutil.copy(f"{run}/metrics.json", f"{out}/metrics.json")
print(f"{out}: epoch {saved['epoch']} of {run} (step {step})")
