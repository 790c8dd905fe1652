# Sourced after .whl/prelude in a GPU call: unpacks the warp-lang parts that two earlier calls left in
# /tmp/stash (benchmarks/stage_warp.sh says how) into /tmp/site, which .whl/prelude put on PYTHONPATH.
if [ ! -f /tmp/stash/part00 ] || [ ! -f /tmp/stash/part01 ]; then
  echo "warp_prelude: /tmp/stash lacks part00 and part01 (a fresh machine: stage them again)" >&2
  return 3 2>/dev/null || exit 3
fi
cat /tmp/stash/part00 /tmp/stash/part01 | tar -xJ -C /tmp/site || { return 3 2>/dev/null || exit 3; }
python3 -c "import warp; print('warp-lang', warp.__version__)" || { return 3 2>/dev/null || exit 3; }
# MuJoCo Warp's compiled kernels from an earlier machine (labeling-warp leaves them in OUT as
# warp_cache.tar.xz.part*), if a call staged them in /tmp/stash too: minutes of compilation saved
if ls /tmp/stash/warp_cache.tar.xz.part* > /dev/null 2>&1; then
  mkdir -p "$HOME/.cache" && cat /tmp/stash/warp_cache.tar.xz.part* | tar -xJ -C "$HOME/.cache" && echo "warp kernel cache unpacked"
fi
