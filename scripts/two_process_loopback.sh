#!/usr/bin/env bash
# Two jax.distributed processes with one CPU device each, on loopback, train the same run as one
# process with one device; prints both runs' per-step losses side by side.
#
#   scripts/two_process_loopback.sh [OUT_DIR] [key=value overrides...]
#
# Default: configs/synthetic_cpu.py at 64 x 80 for 4 steps (3 updates), no validation. Each
# process loads its half of every global batch of 2; process 0 writes the logs and coordinates
# at 127.0.0.1:$PORT (default 12355). tests/test_training.py runs the same check on a tinier model.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-/tmp/ds_pmnet_loopback}"
shift || true
PORT="${PORT:-12355}"
PYTHON="${PYTHON:-python}"
COMMON=(data.root="$OUT/data" data.synthetic.height=64 data.synthetic.width=80 data.synthetic.num_train_scenes=2
        data.synthetic.num_val_scenes=0 train.num_steps=4 train.log_every_steps=1 val.every_steps=0
        val.picture_every_steps=0 "$@")
rm -rf "$OUT/one" "$OUT/two"
mkdir -p "$OUT"

JAX_NUM_CPU_DEVICES=1 "$PYTHON" train.py --config configs/synthetic_cpu.py --workdir "$OUT/one" --no-progress \
    "${COMMON[@]}" > "$OUT/one.log" 2>&1
for i in 0 1; do
  JAX_NUM_CPU_DEVICES=1 "$PYTHON" train.py --config configs/synthetic_cpu.py --workdir "$OUT/two" --no-progress \
      --coordinator_address "127.0.0.1:$PORT" --num_processes 2 --process_id "$i" \
      "${COMMON[@]}" > "$OUT/two_$i.log" 2>&1 &
done
wait

"$PYTHON" - "$OUT" <<'PY'
import json, pathlib, sys
out = pathlib.Path(sys.argv[1])
def losses(run):
    recs = [json.loads(l) for l in (out / run / "metrics.jsonl").read_text().splitlines()]
    return {r["step"]: r["train/loss"] for r in recs if "train/loss" in r}
one, two = losses("one"), losses("two")
start = [json.loads(l) for l in (out / "two" / "metrics.jsonl").read_text().splitlines()][0]
print(f"two-process run: {start['processes']} processes, {start['devices']} devices")
print("step  one process (1 device)   two processes (2 x 1 device)   rel. difference")
for s in sorted(one):
    print(f"{s:4d}  {one[s]:22.9g}   {two[s]:28.9g}   {abs(one[s] - two[s]) / abs(one[s]):.2e}")
PY
