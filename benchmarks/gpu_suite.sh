#!/usr/bin/env bash
# All GPU benchmarks in one device call (each capped so one failure leaves the others' results).
# Usage on the device machine, from the repo root, after installing .whl (see docs/benchmarks.md):
#   OUT=/some/dir bash benchmarks/gpu_suite.sh [names...]   names: env hqp follower train variants
set -u
export JAX_DEFAULT_MATMUL_PRECISION=highest
OUT=${OUT:-out}; mkdir -p "$OUT"
want=${*:-"hqp follower variants train"}
run() { local name=$1 cap=$2; shift 2
  case " $want " in *" $name "*) ;; *) return;; esac
  echo "=== $name (cap ${cap}s): $*"; local t0=$SECONDS
  timeout "$cap" "$@" 2>&1 | grep -v -i -E "warp|^WARNING" | tail -40
  echo "=== $name took $((SECONDS - t0)) s"; }
run env 200 python3 benchmarks/bench_env.py --no-reset-variant --steps 25 --out "$OUT/bench_env.json"
run hqp 75 python3 benchmarks/bench_hqp.py --budget 45 --out "$OUT/bench_hqp.json"
run follower 240 python3 benchmarks/bench_follower.py --envs 4096 --out "$OUT/bench_follower.json"
run variants 70 python3 benchmarks/bench_env.py --variants --out "$OUT/bench_env_variants.json"
run train 120 python3 benchmarks/bench_train.py --num-envs 4096 --followers pd --iterations 3 --no-walk --out "$OUT/bench_train.json"
