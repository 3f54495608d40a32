#!/usr/bin/env bash
# Does an Experiment II run killed mid-episode resume exactly? Runs the same 3-episode run twice: A straight
# through, B killed (SIGKILL) a few seconds into planner episode 2 and then started again with the same
# command. Prints whether every metrics.csv column but the timings is identical.
#
#   bash benchmarks/resume_check.sh pets_reacher cpu fut:beta=15.53,lookahead=1 /tmp/resume_check
set -euo pipefail
task=${1:-pets_reacher}; preset=${2:-cpu}; gate=${3:-fut:beta=15.53,lookahead=1}; out=${4:-/tmp/resume_check}
rm -rf "$out"; mkdir -p "$out"
run() { python -m torchrl_aui exp2 --task "$task" --preset "$preset" --episodes 3 --seeds 0 --gates "$gate" --out "$1"; }

run "$out/A" > "$out/A.log" 2>&1
run "$out/B" > "$out/B.log" 2>&1 &
pid=$!
metrics=$(python -c "import sys; from torchrl_aui.gates import gate_label; print(gate_label(sys.argv[1]))" "$gate")
metrics="$out/B/$metrics/seed0/metrics.csv"
until [ -f "$metrics" ] && [ "$(wc -l < "$metrics")" -ge 3 ]; do sleep 1; done  # header, episodes 0 and 1
sleep 5
pkill -9 -P "$pid" || true; kill -9 "$pid" 2>/dev/null || true; wait "$pid" 2>/dev/null || true
echo "killed with $(($(wc -l < "$metrics") - 1)) episodes logged"
run "$out/B" > "$out/B2.log" 2>&1

python - "$out/A/${metrics#"$out/B/"}" "$metrics" <<'EOF'
import csv, sys

a, b = ([row for row in csv.DictReader(open(path))] for path in sys.argv[1:])
same = len(a) == len(b) and all(ra[k] == rb[k] for ra, rb in zip(a, b) for k in ra if not k.endswith("_time"))
for ra, rb in zip(a, b):
    print(f"episode {ra['iteration']}: reward {ra['episode_reward']} / {rb['episode_reward']}, "
          f"replans {ra['replans']} / {rb['replans']}")
print(f"{len(a)} / {len(b)} rows; every column but the timings identical: {same}")
sys.exit(0 if same else 1)
EOF
