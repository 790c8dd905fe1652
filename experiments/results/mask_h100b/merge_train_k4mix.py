"""python experiments/results/mask_h100b/merge_train_k4mix.py OUT: the training folder with the random-feasible shards' labels pooled to K = 4 (C) and the DBL and HM shards as collected."""
import sys
from palletjax import dataset
from palletjax.io import as_tuples
from palletjax.types import EnvConfig
out = dataset.Dataset(sys.argv[1])
for folder, keep in (("experiments/results/mask_h100b/train", lambda m: m["policy"] != "random"),
                     ("experiments/results/mask_h100b/train_random_k4", lambda m: True)):
    source = dataset.Dataset(folder)
    for entry in source.shards:
        meta = entry["meta"]
        if not keep(meta):
            continue
        arrays = source.read_shard(entry)
        samples = dataset.make_samples(**{name: arrays[name] for name in dataset.FIELDS})
        env = EnvConfig(**{k: as_tuples(v) for k, v in meta["env"].items()})
        out.append(samples, env, meta)
s = out.load()
import numpy as np
print(len(s), {src: sorted(set(s.num_draws[s.source == src].tolist())) for src in np.unique(s.source)})
