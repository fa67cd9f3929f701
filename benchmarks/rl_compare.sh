#!/bin/sh
# D2C against DDPG, TD3 and SAC (tuned preset): pendulum and cart-pole with 3 seeds of 50k env steps each
# (TD3 and SAC continued to 100k),
# swimmer3 with one seed of 200k: benchmarks/results/compare-{pendulum,cartpole,swimmer3}/. Hours of RL
# on 2 cores: run it on a quiet machine and nothing else meanwhile. Rerunning reuses finished RL runs
# (DIR/rl/*/checkpoint, not committed: too large) and D2C's run, and continues shorter RL runs, so a
# larger --rl-steps later only trains the difference.
set -e
STEPS=${STEPS:-50000}
for task in pendulum cartpole; do
    d2c compare "$task" --algos ddpg,td3,sac --preset tuned --rl-steps "$STEPS" --rl-seeds 3 \
        --noise-runs 100 --out "benchmarks/results/compare-$task"
done
# TD3 and SAC were still improving at 50k on both tasks: continue only those runs to 100k
d2c compare pendulum --algos ddpg,td3,sac --preset tuned --rl-steps "$STEPS" --rl-steps-for td3=100000 \
    --rl-steps-for sac=100000 --rl-seeds 3 --noise-runs 100 --out benchmarks/results/compare-pendulum
d2c compare cartpole --algos ddpg,td3,sac --preset tuned --rl-steps "$STEPS" --rl-steps-for td3=100000 \
    --rl-steps-for sac=100000 --rl-seeds 3 --noise-runs 100 --out benchmarks/results/compare-cartpole
d2c compare swimmer3 --algos ddpg,td3,sac --preset tuned --rl-steps "${SWIMMER_STEPS:-200000}" --rl-seeds 1 \
    --noise-runs 100 --out benchmarks/results/compare-swimmer3
