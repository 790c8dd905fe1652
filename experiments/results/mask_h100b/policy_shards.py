"""python experiments/results/mask_h100b/policy_shards.py SOURCE OUT POLICY [POLICY ...]: the shards of
SOURCE collected by those policies, copied (samples and meta as stored) into the dataset folder OUT.
Made /tmp/train_c_dh (dbl hm: relabelled with --add into train_c_dh_k4) and /tmp/train_c_random (random)."""
import sys
from palletjax import dataset
from palletjax.io import as_tuples
from palletjax.types import EnvConfig
source, out, policies = dataset.Dataset(sys.argv[1]), dataset.Dataset(sys.argv[2]), set(sys.argv[3:])
for entry in source.shards:
    meta = entry["meta"]
    if meta["policy"] in policies:
        arrays = source.read_shard(entry)
        samples = dataset.make_samples(**{name: arrays[name] for name in dataset.FIELDS})
        out.append(samples, EnvConfig(**{k: as_tuples(v) for k, v in meta["env"].items()}), meta)
print(f"{len(out)} samples in {out.path}")
