#!/bin/bash
# Screen 5 (issue 12 cause 6): train.prefill_policy=scripted (lane follower into traffic, 20-60 km/h per episode),
# code at wt-s5; reference = screen 4's ref arm (defaults, fixed task, 49e82a5). Three runs at once.
cd /work/wt-s5
export PYTHONPATH=/work/wt-s5
COMMON="train --preset cpu --no-progress --overwrite --set train.total_steps=10000 --set train.eval_every=2500 --set train.eval_episodes=10 --set train.final_eval_episodes=50 --set train.checkpoint_every=5000"
for seed in 0 1 2; do
  /work/main/.venv/bin/python -m dreamer_sac.cli $COMMON --algo dreamer-sac --seed $seed --out /work/runs_screen5/sp_s$seed \
     --set train.prefill_policy=scripted > /work/runs_screen5/sp_s$seed.log 2>&1 &
done
wait
