#!/usr/bin/env bash
# Paper Table 2 on a prepared workspace: Detection + Constant Velocity, FaF*, FutureDet.
#
#   bash scripts/forecast_table.sh [WORKSPACE] [RUNS] [EXTRA fd train --set ...]
#
# WORKSPACE (default ws/demo, made by `fd demo` when missing) is the default simulated world,
# prepared with 10 sweeps. Each model is trained with the default CPU schedule into
# RUNS/<method> (resumed when a run is already there), run on the val split, scored with
# `fd evaluate` (paper profile, K = 1 and 5) into RUNS/eval, and reported as
# RUNS/results_<class>.md. Every step is resumable: rerun the same command after an interrupt.
set -euo pipefail
WS=${1:-ws/demo}
RUNS=${2:-ws/runs}
shift $(( $# > 2 ? 2 : $# ))
FD=${FD:-fd}
if [ ! -f "$WS/prepare.json" ]; then
    "$FD" demo --out "$WS"
fi
mkdir -p "$RUNS/predictions"
for method in futuredet detector faf; do
    run="$RUNS/$method"
    if [ -f "$run/checkpoints/last.pt" ]; then  # resuming a finished run is a no-op
        "$FD" train --data "$WS" --out "$run" --resume
    else
        set_args=()
        for kv in "$@"; do set_args+=(--set "$kv"); done
        "$FD" train --data "$WS" --out "$run" --config "$method" "${set_args[@]}"
    fi
done
"$FD" infer --run "$RUNS/detector" --data "$WS" --split val --method detector \
    --out "$RUNS/detections/detector.parquet"
"$FD" run-baselines --data "$WS" --detections "$RUNS/detections/detector.parquet" --methods cv \
    --split val --out "$RUNS/predictions/detector-cv.parquet"
"$FD" infer --run "$RUNS/faf" --data "$WS" --split val --method faf \
    --out "$RUNS/predictions/faf.parquet"
"$FD" infer --run "$RUNS/futuredet" --data "$WS" --split val --method futuredet \
    --out "$RUNS/predictions/futuredet.parquet"
"$FD" evaluate --data "$WS" --predictions "$RUNS/predictions" --split val --k 1,5 \
    --out "$RUNS/eval"
for cls in car pedestrian; do
    "$FD" report --table results --eval "$RUNS/eval" --class "$cls" \
        --out "$RUNS/results_$cls.md"
done
cat "$RUNS/results_car.md"
