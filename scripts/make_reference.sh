#!/usr/bin/env bash
# Regenerate the reference figures under outputs/reference/ (kept in git; rollout.npz is not).
set -euo pipefail
cd "$(dirname "$0")/.."
export MPLBACKEND=Agg
rm -rf outputs/reference
python train_sim.py hydra.run.dir=outputs/reference/paper_case2 sim.progress=false
python train_sim.py experiment=paper_case1 hydra.run.dir=outputs/reference/paper_case1 sim.progress=false
python train_sim.py experiment=beta_sweep hydra.run.dir=outputs/reference/beta_sweep sim.progress=false
