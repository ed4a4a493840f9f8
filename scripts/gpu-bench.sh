#!/usr/bin/env bash
# The GPU benchmark of issue 19, for whenever a machine with a GPU is at hand (nothing depends
# on it): builds the release binary, runs `bench-splat` (Vulkan and CPU on synthetic 320x240
# scenes) and a 2000-step training of a simulated `small` plot on the Vulkan device that
# `--device auto` picks (a discrete GPU first), and writes every figure as one JSON file with
# the GPU's name and driver. Under 5 minutes on a GPU; on lavapipe it runs, slowly.
#
#   scripts/gpu-bench.sh [OUT.json]        (default gpu-bench.json)
#
# Environment: WHEATD=path (use that binary, no build), PRESET (small), STEPS (2000),
# GAUSSIANS (5000,20000,100000), MAX_GAUSSIANS (50000), DEVICE (auto).
set -euo pipefail
cd "$(dirname "$0")/.."
out=$(realpath -m "${1:-gpu-bench.json}")
if [ -z "${WHEATD:-}" ]; then
  cargo build --release --locked -q
  WHEATD=target/release/wheatd
fi
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
started=$(date +%s)
"$WHEATD" -q bench-splat --json --device "${DEVICE:-auto}" --gaussians "${GAUSSIANS:-5000,20000,100000}" \
  --width 320 --height 240 > "$work/bench.json"
"$WHEATD" -q simulate --preset "${PRESET:-small}" --seed 7 --out "$work/ds" --json > "$work/simulate.json"
"$WHEATD" -q train "$work/ds" --out "$work/train" --steps "${STEPS:-2000}" --backend vulkan \
  --device "${DEVICE:-auto}" --max-gaussians "${MAX_GAUSSIANS:-50000}" --seed 7 --json > "$work/train.json"
gpu=$(nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader 2>/dev/null || true)
python3 - "$work" "$out" "$started" "$gpu" <<'PY'
import json, platform, sys, time
work, out, started, gpu = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
load = lambda name: json.load(open(f"{work}/{name}.json"))
bench, train = load("bench"), load("train")
report = {
    "schema": "wheat3dgs.gpu-bench/1",
    "host": platform.node(),
    "nvidia_smi": gpu.strip() or None,
    "vulkan_device": bench["device"],
    "vulkan_error": bench["device_error"],
    "bench_splat": bench["rows"],
    "train": {k: train[k] for k in ("backend", "device", "driver", "steps", "steps_per_s", "psnr", "ssim",
                                    "gaussians", "final_loss", "time_s", "peak_backend_bytes")},
    "wall_s": round(time.time() - started, 1),
}
json.dump(report, open(out, "w"), indent=2)
print(f"{out}: {report['vulkan_device'] or 'no Vulkan device'}; train {train['backend']} "
      f"{train['steps_per_s']:.2f} steps/s, held-out PSNR {train['psnr']}; {report['wall_s']} s")
PY
