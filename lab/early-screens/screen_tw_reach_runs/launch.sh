#!/bin/bash
# Screen 3 (issue 12 causes 6 and 3): cpu preset, bf16 (auto), 10k env steps, seeds 0-2, code at wt-s3 (76a6bcb)
cd /work/wt-s3
export PYTHONPATH=/work/wt-s3
COMMON="train --algo dreamer-sac --preset cpu --no-progress --overwrite --set train.total_steps=10000 --set train.eval_every=2500 --set train.eval_episodes=10 --set train.final_eval_episodes=50 --set train.checkpoint_every=5000"
for seed in 0 1 2; do
  /work/main/.venv/bin/python -m dreamer_sac.cli $COMMON --seed $seed --out /work/runs_screen3/tw10_s$seed \
     --set world_model.terminal_weight=10 > /work/runs_screen3/tw10_s$seed.log 2>&1 &
  /work/main/.venv/bin/python -m dreamer_sac.cli $COMMON --seed $seed --out /work/runs_screen3/reach_s$seed \
     --set dreamer_sac.imagined_weighting=reach > /work/runs_screen3/reach_s$seed.log 2>&1 &
done
wait
