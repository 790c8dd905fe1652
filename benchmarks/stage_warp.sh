#!/usr/bin/env bash
# Pack warp-lang (MuJoCo Warp's runtime, PhysicsConfig.mjx_impl="warp") for the GPU machine, which lacks
# it and takes at most 64 MiB a call with the working tree: the wheel for Python 3.12 without its
# examples, tests and CPU compiler (warp-clang.so, loaded only if present), xz-compressed, in two parts
# (.warp1/part00, .warp2/part01, git-ignored). Then, each call within the machine's 30 s warm window:
#   run carry [".warp1"]: mkdir -p /tmp/stash && cp .warp1/part00 /tmp/stash/
#   run carry [".warp2"]: test -f /tmp/stash/part00 && cp .warp2/part01 /tmp/stash/
#   run carry [".whl"]:   source .whl/prelude && source benchmarks/warp_prelude.sh && bash benchmarks/gpu_suite.sh labeling-warp
# labeling-warp leaves MuJoCo Warp's compiled kernels in OUT (warp_cache.tar.xz.part*): copied into a
# git-ignored folder here and staged to /tmp/stash by one more short call, warp_prelude.sh unpacks them.
# Usage, from the repo root: bash benchmarks/stage_warp.sh   (about 3 minutes of xz on 2 cores)
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
version=$(python3 -c "import importlib.metadata as m; print(m.version('warp-lang'))")
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 -d "$work" "warp-lang==$version"
(cd "$work" && python3 -m zipfile -e warp_lang-*.whl tree)
rm -rf "$work/tree/warp/examples" "$work/tree/warp/tests" "$work/tree/warp/bin/warp-clang.so"
tar -C "$work/tree" -cf - . | xz -9 -T2 > "$work/warp.tar.xz"
rm -rf .warp1 .warp2 && mkdir -p .warp1 .warp2
split -b 44000000 -d "$work/warp.tar.xz" "$work/part"
if [ -f "$work/part02" ] || [ ! -f "$work/part01" ]; then
  echo "stage_warp: the packed wheel is not two parts of 44 MB; change the split and the staging calls" >&2; exit 1
fi
mv "$work/part00" .warp1/ && mv "$work/part01" .warp2/
for path in /.warp1/ /.warp2/; do grep -qxF "$path" .git/info/exclude || echo "$path" >> .git/info/exclude; done
ls -la .warp1 .warp2
echo "warp-lang $version staged"
