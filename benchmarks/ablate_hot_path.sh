#!/usr/bin/env bash
# Issue 8: what each hot-path choice is worth, measured one at a time against the current code
# (alternating fresh processes; the 'baseline' side has the choice undone). ~15 min on 2 cores.
#   PY=.venv/bin/python bash benchmarks/ablate_hot_path.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python}
R=benchmarks/results/ablations
mkdir -p $R
run() { echo "+ $*"; "$@"; }
A="--fresh --rounds 3 --iters 3 --warmup 2"
run "$PY" benchmarks/iteration.py $A --ab-env DREAMER_SAC_KEEP_FREED_MEMORY=0 --out $R/malloc_default.json
run "$PY" benchmarks/iteration.py $A --ab no_channels_last --out $R/no_channels_last.json
run "$PY" benchmarks/iteration.py $A --ab fused_adam --out $R/fused_adam.json
run "$PY" benchmarks/iteration.py $A --ab cat_critic --out $R/cat_critic.json
run "$PY" benchmarks/iteration.py $A --ab channels_last_weights --out $R/channels_last_weights.json
run "$PY" benchmarks/iteration.py $A --ab compile_convnets --out $R/compile_convnets.json
