"""python experiments/results/mask_h100b/epoch_run.py RUN STEP OUT: a copy of the `train-mask` folder RUN
whose network is the one trained up to checkpoint STEP (that checkpoint's current params, not the
best epoch's it also holds), so `mask_iou.py --run OUT` scores that epoch (its checkpoint and metrics.json name it the best epoch). Made k4allmass13_last:
`epoch_run.py /tmp/runs/k4allmass13 1703 /tmp/runs/k4allmass13_last` (step 1703 = epoch 13 of 131 steps)."""
import json
import sys

from palletjax import checkpoint, io
from palletjax.mask_model import LEGACY_TRAIN_DEFAULTS, restore_training, selection_score

run, step, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
_, state, saved = restore_training(run, step)
epoch = saved["epoch"]
record = saved["history"][epoch - 1]  # that epoch's validation metrics, as training logged them
state["best_params"] = state["params"]
select_on = saved["train"].get("select_on", LEGACY_TRAIN_DEFAULTS["select_on"])
saved.pop("best_iou", None)  # older checkpoints' name for best_score
saved.update(best_epoch=epoch, stale_epochs=0, best_score=selection_score(record, select_on))
checkpoint.save(out, step, state, saved)
with open(f"{run}/metrics.json") as file:
    metrics = json.load(file)
metrics.update(best_epoch=epoch, step=step,
               validation={k.removeprefix("validation/"): v for k, v in record.items() if k.startswith("validation/")})
io.atomic_write_json(f"{out}/metrics.json", metrics)
print(f"{out}: epoch {epoch} of {run} (step {step})")
