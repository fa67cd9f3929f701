#!/bin/sh
# D2C against DDPG, TD3 and SAC (tuned preset, 3 seeds, 50k env steps each) on pendulum and cart-pole:
# benchmarks/results/compare-{pendulum,cartpole}/. Hours of RL on 2 cores: run it on a quiet machine and
# nothing else meanwhile. Rerunning reuses finished RL runs (DIR/rl/*/checkpoint, not committed: too
# large) and continues shorter ones, so a larger --rl-steps later only trains the difference.
set -e
STEPS=${STEPS:-50000}
for task in pendulum cartpole; do
    d2c compare "$task" --algos ddpg,td3,sac --preset tuned --rl-steps "$STEPS" --rl-seeds 3 \
        --noise-runs 100 --out "benchmarks/results/compare-$task"
done
