"""python experiments/results/mask_h100b/merge_train_c_k4.py OUT: train_c with every shard that
train_c_dh_k4 relabelled (DBL and HM, `relabel --add --draws 3 --engine c`: K = 4) taken from there,
the rest (the random-feasible shards, and DBL / HM shards the relabel had not reached) as collected (K = 1)."""
import sys

import numpy as np

from palletjax import dataset
from palletjax.io import as_tuples
from palletjax.types import EnvConfig

root = "experiments/results/mask_h100b"
out, relabelled = dataset.Dataset(sys.argv[1]), dataset.Dataset(f"{root}/train_c_dh_k4")
done = relabelled.hashes()
for folder, keep in ((relabelled, lambda hashes: True), (dataset.Dataset(f"{root}/train_c"), lambda hashes: not hashes <= done)):
    for entry in folder.shards:
        arrays = folder.read_shard(entry)
        if keep(set(arrays["sample_hash"].tolist())):
            samples = dataset.make_samples(**{name: arrays[name] for name in dataset.FIELDS})
            out.append(samples, EnvConfig(**{k: as_tuples(v) for k, v in entry["meta"]["env"].items()}), entry["meta"])
s = out.load()
print(len(s), {src: {int(k): int(np.sum((s.source == src) & (s.num_draws == k))) for k in np.unique(s.num_draws)}
               for src in np.unique(s.source)})
