#!/bin/bash
# Screen 6 (issue 12 cause 6): dreamer_sac.actor_critic_updates=4 (four SAC updates per world-model update),
# code at wt-s6; reference = screen 4's ref arm (defaults, fixed task, 49e82a5). Three runs at once.
cd /work/wt-s6
export PYTHONPATH=/work/wt-s6
COMMON="train --preset cpu --no-progress --overwrite --set train.total_steps=10000 --set train.eval_every=2500 --set train.eval_episodes=10 --set train.final_eval_episodes=50 --set train.checkpoint_every=5000"
for seed in 0 1 2; do
  /work/main/.venv/bin/python -m dreamer_sac.cli $COMMON --algo dreamer-sac --seed $seed --out /work/runs_screen6/acu4_s$seed \
     --set dreamer_sac.actor_critic_updates=4 > /work/runs_screen6/acu4_s$seed.log 2>&1 &
done
wait
