"""Copy dataset shards (samples and meta as stored) into a new dataset folder: every shard of the
--relabelled folders, then every shard of the --base folders whose samples those do not hold;
--policies keeps only the shards those planners collected. A base shard the relabelled folders hold
only part of is refused (`relabel` writes one shard for each shard it reads), and so is an input
folder that is missing or empty. How the relabelled training sets were put together, from the
repository root with R=experiments/results/mask_h100b (the relabelled folders came from `palletjax
relabel --add --draws 3 --engine c`, so K = 4 where relabelled and K = 1 elsewhere):

  M=$R/merge_shards.py
  python $M /tmp/train_c_dh --base $R/train_c --policies dbl hm          # what train_c_dh_k4 relabelled
  python $M /tmp/train_c_random --base $R/train_c --policies random      # what train_c_random_k4 relabelled
  python $M /tmp/train_k4r --base $R/train --relabelled $R/train_random_k4 --relabelled-after   # k4random's
  python $M /tmp/train_c_k4full --base $R/train_c --relabelled $R/train_c_dh_k4
      # train-mask --data $R/train /tmp/train_c_k4full: k4fullmass13. k4mass13 trained on the same
      # command's output when train_c_dh_k4 held its first 1,211 samples (6 of its 12 shards)
  python $M /tmp/train_c_k4all --base $R/train_c --relabelled $R/train_c_dh_k4 $R/train_c_random_k4
      # train-mask --data /tmp/train_k4r /tmp/train_c_k4all: k4allmass13
"""
import argparse

import numpy as np

from palletjax import dataset
from palletjax.io import as_tuples
from palletjax.types import EnvConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", help="the new dataset folder (must not hold shards yet)")
    parser.add_argument("--base", nargs="+", required=True, help="dataset folders as collected")
    parser.add_argument("--relabelled", nargs="*", default=[], help="folders whose shards replace the base's")
    parser.add_argument("--policies", nargs="*", default=None, help="keep only shards of these planners")
    parser.add_argument("--relabelled-after", action="store_true",
                        help="the base's shards first (the sample order, and so the training batches, of k4random)")
    args = parser.parse_args()
    out = dataset.Dataset(args.out)
    if len(out):
        raise SystemExit(f"out: {args.out} already holds {len(out)} samples; give a new folder")
    base, relabelled = ([dataset.Dataset(path) for path in paths] for paths in (args.base, args.relabelled))
    for flag, folders in (("--base", base), ("--relabelled", relabelled)):
        for folder in folders:
            if not len(folder):
                raise SystemExit(f"{flag}: {folder.path} is not a dataset folder holding samples")
    covered = set().union(*(folder.hashes() for folder in relabelled))
    sources = [(folder, False) for folder in relabelled] + [(folder, True) for folder in base]
    for folder, from_base in sorted(sources, key=lambda source: source[1] != args.relabelled_after):
        for entry in folder.shards:
            meta = entry["meta"]
            if args.policies is not None and meta["policy"] not in args.policies:
                continue
            arrays = folder.read_shard(entry)
            hashes = set(arrays["sample_hash"].tolist())
            if from_base and hashes & covered:
                if not hashes <= covered:
                    raise SystemExit(f"--base: shard {entry['file']} of {folder.path} is only partly relabelled")
                continue  # relabelled: taken from there
            samples = dataset.make_samples(**{name: arrays[name] for name in dataset.FIELDS})
            out.append(samples, EnvConfig(**{k: as_tuples(v) for k, v in meta["env"].items()}), meta)
    s = out.load()
    counts = {str(src): {int(k): int(np.sum((s.source == src) & (s.num_draws == k))) for k in np.unique(s.num_draws)}
              for src in np.unique(s.source)}
    print(f"{len(s)} samples in {args.out}; by planner and K: {counts}")


if __name__ == "__main__":
    main()
