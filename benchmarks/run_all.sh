#!/usr/bin/env bash
# Issue 8: every performance measurement, one after another, then the results table.
# Run on an otherwise idle machine (about 55 min on 2 CPU cores); `make bench` calls this.
#   PY=.venv/bin/python bash benchmarks/run_all.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python}
R=benchmarks/results
run() { echo "+ $*"; "$@"; }
# target 1: ours vs SheepRL 0.8.4 (its own environment .bench_env, made on first use)
run "$PY" benchmarks/iteration.py --sheeprl --fresh --channels 3 --rounds 5 --iters 3 --warmup 2 --out $R/iteration_64_rgb.json
run "$PY" benchmarks/iteration.py --sheeprl --fresh --rounds 5 --iters 3 --warmup 2 --out $R/iteration_64.json
run "$PY" benchmarks/iteration.py --sheeprl --fresh --channels 3 --sheeprl-keep-freed-memory --rounds 4 --iters 3 --warmup 2 --out $R/iteration_64_rgb_sheeprl_keep_memory.json
run "$PY" benchmarks/iteration.py --sheeprl --fresh --image-size 84 --rounds 4 --iters 3 --warmup 2 --out $R/iteration_84.json
run "$PY" benchmarks/iteration.py --sheeprl --fresh --channels 3 --threads 1 --rounds 2 --iters 2 --warmup 1 --out $R/iteration_64_rgb_1thread.json
# before/after the issue-8 hot-path work: the package as of commit 8a672f9 on the 'baseline' side
BEFORE=$(mktemp -d)
git archive 8a672f9 dreamer_sac | tar -x -C "$BEFORE"
run "$PY" benchmarks/iteration.py --baseline-root "$BEFORE" --fresh --rounds 3 --iters 3 --warmup 2 --out $R/before_after_64.json
run "$PY" benchmarks/iteration.py --preset cpu --seq 16 --threads 1 --baseline-root "$BEFORE" --fresh --rounds 3 --iters 4 --warmup 2 --out $R/before_after_cpu_preset.json
rm -rf "$BEFORE"
# target 4: scaling with H and B
run "$PY" benchmarks/iteration.py --scaling --rounds 3 --iters 2 --warmup 1 --out $R/scaling_64.json
# targets 2 and 3: acting cost; replay size and peak RSS of a cpu run
run "$PY" benchmarks/acting.py --out $R/acting.json
run "$PY" benchmarks/acting.py --memory --out $R/memory.json
run "$PY" benchmarks/summarize.py --write
