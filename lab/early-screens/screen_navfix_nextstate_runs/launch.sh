#!/bin/bash
# Screen 4 (issue 12): the fixed task (navigation at speed, bounded Eq. 4), code at wt-s4 (49e82a5).
# Dreamer-SAC defaults (the new reference) and model-free SAC, cpu preset, 10k env steps, seeds 0-2, all six at once.
cd /work/wt-s4
export PYTHONPATH=/work/wt-s4
COMMON="train --preset cpu --no-progress --overwrite --set train.total_steps=10000 --set train.eval_every=2500 --set train.eval_episodes=10 --set train.final_eval_episodes=50 --set train.checkpoint_every=5000"
for seed in 0 1 2; do
  /work/main/.venv/bin/python -m dreamer_sac.cli $COMMON --algo dreamer-sac --seed $seed --out /work/runs_screen4/dsac_s$seed \
     > /work/runs_screen4/dsac_s$seed.log 2>&1 &
  /work/main/.venv/bin/python -m dreamer_sac.cli $COMMON --algo sac --seed $seed --out /work/runs_screen4/sac_s$seed \
     > /work/runs_screen4/sac_s$seed.log 2>&1 &
done
wait
