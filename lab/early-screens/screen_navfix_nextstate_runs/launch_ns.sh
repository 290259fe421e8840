#!/bin/bash
# Screen 4, third arm: world_model.head_input=next_state (issue 12 cause 6), code at wt-s4b (b1508d4; same task
# code as wt-s4, plus the switch). Started ~16 min after the first six (replaces a horizon=2 arm stopped at 2k steps).
cd /work/wt-s4b
export PYTHONPATH=/work/wt-s4b
COMMON="train --preset cpu --no-progress --overwrite --set train.total_steps=10000 --set train.eval_every=2500 --set train.eval_episodes=10 --set train.final_eval_episodes=50 --set train.checkpoint_every=5000"
for seed in 0 1 2; do
  /work/main/.venv/bin/python -m dreamer_sac.cli $COMMON --algo dreamer-sac --seed $seed --out /work/runs_screen4/ns_s$seed \
     --set world_model.head_input=next_state > /work/runs_screen4/ns_s$seed.log 2>&1 &
done
wait
