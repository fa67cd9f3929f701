#!/usr/bin/env bash
# The sweep target of the tracker's issue 13: benchmarks/sweep-paper.toml into
# benchmarks/results/sweep-paper/ (sweep.json records the wall time and the sum of
# the job times; sweep.md the table; noise-<task>.png the curves). Run it on a quiet
# machine; rerunning resumes. Extra arguments go to d2c sweep, e.g. --address HEAD:6379
# for a cluster or --cpus N for the local instance.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHONPATH=src${PYTHONPATH:+:$PYTHONPATH} python -m d2c.cli sweep benchmarks/sweep-paper.toml \
  --out benchmarks/results/sweep-paper "$@"
