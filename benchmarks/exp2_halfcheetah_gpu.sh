#!/usr/bin/env bash
# Experiment II on HalfCheetah at a reduced budget, sized for one device call (under 10 minutes on one GPU):
# PETS and the paper's two online HalfCheetah gates (FUT01 beta 0.1, BICHO10 beta 0.05), seed 0, --episodes
# planner episodes of 1000 steps each at the `paper` preset, then the Experiment II report. The runs are
# resumable: calling the script again (same --out) continues them, so a call cut short by its time limit loses
# at most the episode in progress. The paper trains 400 episodes.
#
#   bash benchmarks/exp2_halfcheetah_gpu.sh --episodes 4 --out runs/exp2_halfcheetah      # on cuda
#   bash benchmarks/exp2_halfcheetah_gpu.sh --device cpu --smoke --out /tmp/exp2_hc       # CPU smoke test
set -euo pipefail

device=cuda
episodes=4
out=runs/exp2_halfcheetah
sets=()
while [ $# -gt 0 ]; do
    case "$1" in
        --device) device=$2; shift 2 ;;
        --episodes) episodes=$2; shift 2 ;;
        --out) out=$2; shift 2 ;;
        --smoke) episodes=1; sets=(--set task_horizon=20 population=8 elites=2 iterations=1 particles=5 epochs=1
                                   hidden=16); shift ;;
        *) echo "exp2_halfcheetah_gpu.sh: unknown argument $1 (use --device, --episodes, --out, --smoke)" >&2
           exit 2 ;;
    esac
done

python -m torchrl_aui exp2 --task pets_halfcheetah --preset paper --episodes "$episodes" --seeds 0 \
    --gates baseline fut:beta=0.1,lookahead=1 bicho:beta=0.05,lookahead=10 --device "$device" --out "$out" \
    "${sets[@]}"
python -m torchrl_aui report --runs "$out" --out "$out/report"
