#!/usr/bin/env bash
# One training chunk in one device command, resumable across commands and machines.
#
# A full checkpoint at 4096 envs (~75 MB) cannot come back through $OUT, so each chunk starts from
# the learner part of the last one (--init-from: parameters, optimisers, normaliser, curricula,
# iteration; fresh envs) and returns its own learner part as $OUT/learner.tar (~5.5 MB).
#
# Usage on the device machine, from the repo root, after installing .whl (docs/benchmarks.md):
#   bash benchmarks/device_train_chunk.sh CONFIG MINUTES [LEARNER_DIR|-] [TRAIN OPTIONS...]
# ('-': no learner to start from; the options go to wbcl_jax.train, e.g. --set wbc.max_iter=6)
# Prefix WBCL_GIT_REVISION=$(git rev-parse HEAD), expanded here, into the device command: the device's
# copy of the checkout carried a stale .git on 2026-12-23, so checkpoints recorded an older revision.
# Here, between chunks: mkdir -p .ckpt/flat && tar xf /work/.device/N/learner.tar -C .ckpt/flat
# and carry [".whl", ".ckpt"] with LEARNER_DIR=.ckpt/flat/learner on the next call
# (and mkdir -p .jaxcache && tar xf /work/.device/N/jaxcache.tar -C .jaxcache; carry ".jaxcache" too).
set -u
cfg=$1; minutes=$2; from=${3:-}; [ "$from" = "-" ] && from=; shift $(( $# < 3 ? $# : 3 ))
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
# A persistent compile cache in the (ignored) checkout: the device keeps ignored files between calls on a
# warm machine, so the next chunk of the same config skips the 2-3 minute compile.
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$PWD/.jaxcache} JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=5
OUT=${OUT:-out}; mkdir -p "$OUT"
run=/tmp/train_chunk
rm -rf "$run" "$OUT/learner"
init=(); [ -n "$from" ] && init=(--init-from "$from")
python3 -m wbcl_jax.train --config "$cfg" --out "$run" --chunk-minutes "$minutes" --keep 1 --log-every 5 \
  --no-progress --learner-out "$OUT/learner" "${init[@]}" "$@" 2>&1 | grep -v -i -E "warp|^WARNING" | tail -20
cp "$run/metrics.jsonl" "$run/status.json" "$OUT/" 2>/dev/null
(cd "$OUT" && [ -d learner ] && tar cf learner.tar learner && rm -rf learner)
# The compile cache comes back too when it fits one returned file (carry .jaxcache on the next call:
# a fresh machine of the same card kind then skips the compile as well).
cache=$JAX_COMPILATION_CACHE_DIR
if [ -d "$cache" ]; then
  mb=$(du -sm "$cache" | cut -f1)
  if [ "$mb" -lt 15 ]; then tar cf "$OUT/jaxcache.tar" -C "$cache" . && echo "compile cache: ${mb} MiB -> \$OUT/jaxcache.tar"
  else echo "compile cache: ${mb} MiB, too big to bring back"; fi
fi
python3 - "$run/metrics.jsonl" <<'EOF'
import json, sys
keys = ("env/reward", "env/lin_vel_error", "perf/env_steps_per_s", "curriculum/cmd_progress",
        "env/episode_length", "env/follower_iterations")
for line in list(open(sys.argv[1]))[-30:]:
    r = json.loads(line)
    print(r["iteration"], r["env_steps"], *[f"{k.split('/')[-1]}={r.get(k, float('nan')):.3f}" for k in keys])
print("terrain levels by column:", " ".join(f"{k[len('terrain/level_'):]}={v:.2f}" for k, v in r.items()
                                            if k.startswith("terrain/level_")))
EOF
