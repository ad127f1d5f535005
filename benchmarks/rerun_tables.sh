#!/usr/bin/env bash
# Rerun every accuracy and speed table of RESULTS.md after a change of the default configuration (a new
# fingerprint: every cached map is rebuilt), in one go, each table's own command, logs under $WORK/logs.
#   TEXTINPLACE_WORK=runs/benchmarks [BEFORE_TREE=DIR] benchmarks/rerun_tables.sh [--quick] [--from NAME] [--dry-run]
# --from NAME starts at the table NAME (the names below; their logs are $WORK/logs/NAME.log), e.g. after
# a stopped run: the maps it built are kept and reused.
# --dry-run prints each table's command line and runs none (tests/test_benchmarks.py checks its scripts exist).
# --quick leaves out the two 5-floor `full` buildings (about 10,000 images each: ~40 min apiece with
# one extraction process per core on 2 cores). The whole run: ~2.5 h on the 2-core development machine.
# The training section's heads are not retrained (their M1 features do not depend on the detector
# settings); their rows are re-evaluated from the new maps.
set -euo pipefail
cd "$(dirname "$0")/.."
export TEXTINPLACE_WORK="${TEXTINPLACE_WORK:-runs/benchmarks}" TEXTINPLACE_THREADS="${TEXTINPLACE_THREADS:-1}"
python="${PYTHON:-.venv/bin/python}"
textinplace="$(dirname "$python")/textinplace"
synth="${SYNTH:-runs/synth}"  # the buildings rendered with walks (rendered here when absent)
logs="$TEXTINPLACE_WORK/logs"
mkdir -p "$logs"
quick="" start="" dry=""
while [ $# -gt 0 ]; do
  case "$1" in
    --quick) quick=1 ;;
    --dry-run) dry=1 ;;
    --from) start="$2"; shift ;;
    *) echo "unknown argument $1 (expected --quick, --from NAME, --dry-run)" >&2; exit 2 ;;
  esac
  shift
done
reached() {  # is the table NAME at or past --from?
  [ -z "$start" ] || [ "$start" = "$1" ] && start=""
  [ -z "$start" ]
}
run() {  # name, then the command's arguments
  local name="$1"
  shift
  reached "$name" || return 0
  echo "$(date -u +%FT%TZ) $name: $*"
  [ -n "$dry" ] || "$python" "$@" >"$logs/$name.log" 2>&1
}
run icdar2015 benchmarks/icdar2015.py --det-sides 960,1280
run text_settings benchmarks/text_settings.py
run coarse_to_fine benchmarks/coarse_to_fine.py --coarse 0,480,640 --dilation on,off
run ie_tower benchmarks/ie_tower.py --backbones effnet,ppocr --det-sides 960
run train_ie_tower_eval benchmarks/train_ie_tower.py --evaluate ppocr-boq-small-ietower \
  --eval-cache "$TEXTINPLACE_WORK/ie-tower/.textinplace"
run corridor benchmarks/corridor.py
if reached demo; then
  echo "$(date -u +%FT%TZ) demo: textinplace demo"
  [ -n "$dry" ] || "$textinplace" demo >"$logs/demo.log" 2>&1
fi
run demo_variants benchmarks/rerank_variants.py runs/demo/building-demo-0 --cache runs/demo/maps --name demo_variants
run synthetic_demo benchmarks/synthetic.py --preset demo --backbones effnet --det-side 640
[ -d "$synth/demo-traj" ] || [ -n "$dry" ] || "$textinplace" synth "$synth/demo-traj" --preset demo --seed 0 --trajectories
[ -d "$synth/demo-traj-dense" ] || [ -n "$dry" ] ||
  "$textinplace" synth "$synth/demo-traj-dense" --preset demo --seed 0 --trajectories --frame-spacing 0.25
run streams benchmarks/streams.py --sets ie_tower,corridor,synthetic --synthetic "$synth/demo-traj" --lengths 4,16,all
run streams_sweep_tune_all benchmarks/streams.py --sets ie_tower --ie-sets tune-all --lengths all --sweep \
  --sweep-set tune-all --name streams_sweep_tune_all
if reached demo_walks_eval; then  # the rendered walks' per-query answers behind docs/img's stream figures
  echo "$(date -u +%FT%TZ) demo_walks_eval: textinplace eval $synth/demo-traj --stream (and --stream-heights)"
  [ -n "$dry" ] || "$textinplace" eval "$synth/demo-traj" --stream --json benchmarks/results/demo_walks_eval.json \
    >"$logs/demo_walks_eval.log" 2>&1
  [ -n "$dry" ] || "$textinplace" eval "$synth/demo-traj" --stream --stream-heights \
    --json benchmarks/results/demo_walks_eval_heights.json >"$logs/demo_walks_eval_heights.log" 2>&1
fi
# the timing tables last, once the accuracy runs (and anything else started beside them) are over
run latency benchmarks/latency.py --images 40 --det-sides 640,960
before=()  # BEFORE_TREE=DIR (git archive <old commit> | tar -x -C DIR): the old default beside the new one
[ -n "${BEFORE_TREE:-}" ] && before=(--tree "before=$BEFORE_TREE")
run text_speed benchmarks/text_speed.py "${before[@]}" --tree now=. --queries 20 --database 10 --rounds 2 \
  --name text_speed_rerun
run indexing benchmarks/indexing.py --images 96 --rounds 2
run stream_cost benchmarks/stream_cost.py --synthetic "$synth/demo-traj" "$synth/demo-traj-dense" --coarse 480,320 \
  --whole-walks
run serving_streams benchmarks/serving_streams.py
run figures benchmarks/figures.py  # from streams, demo_walks_eval, latency, stream_cost and scale's JSON
if [ -z "$quick" ]; then
  run synthetic_full benchmarks/synthetic.py --preset full --backbones effnet --det-side 640
  [ -d "$synth/full-traj" ] || [ -n "$dry" ] || "$textinplace" synth "$synth/full-traj" --preset full --seed 0 --trajectories
  run streams_full benchmarks/streams.py --sets synthetic --synthetic "$synth/full-traj" --det-side 640 \
    --lengths 4,all --name streams_full
fi
echo "$(date -u +%FT%TZ) done: benchmarks/results/*.md hold the new tables"
