#!/usr/bin/env bash
# The GPU numbers of docs/speed.md in one call, written to one JSON:
#   1. benchmarks/planner.py (ours, its matmul floor, iCEM, TorchRL's stock CEMPlanner) at the `cpu` and
#      `paper` Cartpole presets, on the device;
#   2. one FUT-gated PETS Cartpole training run on the device (a random episode, then one planner episode at
#      the `large` preset): its metrics.csv row (reward, replanning, plan time, FLOPs);
#   3. one Experiment I episode with the same gate on the checkpoint that run wrote, on the device.
# Meant to finish in under 5 minutes on one GPU.
#
#   bash benchmarks/gpu.sh --out gpu.json                        # on cuda
#   bash benchmarks/gpu.sh --device cpu --smoke --out /tmp/gpu.json  # the CPU smoke test: small sizes
set -euo pipefail

device=cuda
out=gpu.json
smoke=0
while [ $# -gt 0 ]; do
    case "$1" in
        --device) device=$2; shift 2 ;;
        --out) out=$2; shift 2 ;;
        --smoke) smoke=1; shift ;;
        *) echo "gpu.sh: unknown argument $1 (use --device DEVICE, --out FILE, --smoke)" >&2; exit 2 ;;
    esac
done

here=$(cd "$(dirname "$0")" && pwd)
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

if [ "$smoke" = 1 ]; then
    presets=(cpu); reps=1; train_preset=cpu; train_set=(--set population=20 elites=2 iterations=1 epochs=1)
else
    presets=(cpu paper); reps=5; train_preset=large; train_set=()
fi

python "$here/planner.py" --device "$device" --presets "${presets[@]}" --reps "$reps" --no-check \
    --json "$tmp/planner.json"
python -m torchrl_aui train --task pets_cartpole --preset "$train_preset" --episodes 1 --seeds 0 \
    --gates fut:beta=4,lookahead=1 --device "$device" --logger none --out "$tmp/train" "${train_set[@]}"
python -m torchrl_aui exp1 --checkpoint "$tmp/train/seed0/checkpoint.pt" --seeds 0 --gates fut:beta=4,lookahead=1 \
    --device "$device" --out "$tmp/exp1"

python - "$tmp/planner.json" "$tmp/train/seed0/metrics.csv" "$tmp/exp1/episodes.jsonl" "$out" "$device" \
    "$train_preset" <<'EOF'
import csv, json, sys

planner, metrics, episodes, out, device, preset = sys.argv[1:]
with open(planner) as f:
    result = json.load(f)
with open(metrics) as f:
    rows = list(csv.DictReader(f))
result["gated_episode"] = {"task": "pets_cartpole", "preset": preset, "gate": "fut:beta=4,lookahead=1",
                           "device": device, **{k: float(v) for k, v in rows[-1].items()}}
with open(episodes) as f:
    record = json.loads(f.readline())
result["exp1_episode"] = {"device": device, **{k: record[k] for k in ("spec", "seed", "reward", "replans", "wall")}}
with open(out, "w") as f:
    json.dump(result, f, indent=1)
print(f"wrote {out}: {result['info']['device_name']}")
EOF
