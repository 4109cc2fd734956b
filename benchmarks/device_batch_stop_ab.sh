#!/usr/bin/env bash
# GPU A/B of FollowerConfig.batch_stop in one device command (docs/hqp.md, "The batch's iteration tail"):
# the training step's env steps/s with flat_stiff.json as is (max_iter 5, batch_stop 0.05) and with the
# follower's defaults (max_iter 12, batch_stop 0), then the follower alone on 4096 random-target states.
# Usage on the device machine, from the repo root, after installing .whl (docs/benchmarks.md).
set -u
export JAX_DEFAULT_MATMUL_PRECISION=highest PYTHONUNBUFFERED=1
OUT=${OUT:-out}; mkdir -p "$OUT"
python3 - <<'PY'
import json
d = json.load(open("experiments/flat_stiff.json"))
json.dump(d, open("/tmp/stiff_stop.json", "w"))
d["wbc"].pop("batch_stop"); d["wbc"].pop("max_iter")
json.dump(d, open("/tmp/stiff_default.json", "w"))
PY
for c in stiff_default stiff_stop; do
  echo "=== train $c"
  timeout 200 python3 benchmarks/bench_train.py --config /tmp/$c.json --num-envs 4096 --followers wbc --iterations 3 \
    --no-walk --out "$OUT/train_$c.json" 2>&1 | grep -v -i -E "warp|^WARNING" | tail -8
done
echo "=== follower"
timeout 170 python3 benchmarks/bench_follower.py --envs 4096 --reps 3 --no-single --only-follower --target-spread 0.3 \
  --max-iter 5,12,16 --batch-stop 0,0.05 --out "$OUT/follower_batch_stop.json" 2>&1 | grep -E "max_iter|rror"
