#!/bin/bash
# One GPU session of the paper grid (docs/results.md, "Running the GPU grid").
#
# Runs detached from the shell that starts it, so nothing is cut at a call's time limit and
# no cell has to resume (a resume repeats the ~2-minute train-step compile):
#
#   setsid nohup bash benchmarks/gpu_session.sh > /dev/null 2>&1 < /dev/null &
#   bash benchmarks/gpu_session.sh watch 480   # wait <= 480 s (less when a cell is recorded), print progress, pack into $OUT
#   bash benchmarks/gpu_session.sh cut drift-chunk 42   # cut cells of the running grid (resumable)
#   bash benchmarks/gpu_session.sh deadline 1150        # the running grid's deadline: 1150 s from now
#   bash benchmarks/gpu_session.sh carry-in             # what a start does first (below)
#
# It starts by copying the compiled demo-generation programs carried for this card's kind
# (.jaxcache/<card>/, from `benchmarks/carried_programs.py keep`; the call must name
# .jaxcache/<card> in its carry) into the compilation cache; a watch packs the ones the
# dataset's generation wrote into $OUT/generation_programs.tar, for `carried_programs.py keep`.
#
# What it runs, in order, with every program given an equal slice of the card's memory:
#   * the GPU tests (tests marked `gpu`), beside the demo dataset's generation;
#   * `paper_table.py run` for $CELLS x $SEEDS at $BUDGET, $JOBS at a time, no deadline,
#     appending to $LOG/paper_grid.jsonl (copy it into docs/results/paper_grid.jsonl); it
#     compiles the cells' train steps ahead beside the dataset's generation, and each cell's
#     evaluation from its first checkpoint while it trains (`CompileAhead` there);
#   * when $CELLS has flow, as soon as flow is trained and beside the other cells'
#     evaluations: with NOISE0=1 (the default) flow's final checkpoint evaluated
#     deterministically (`--noise-scale 0`, at 10, 5 and 1 steps) on the cell's episodes,
#     which on the CPU and in the session-35 GPU pilot lifted flow-10 far above its sampled
#     score (docs/cpu_studies.md, "Sampling temperature and steps"); with CURVE=1 its learning
#     curves (at each of $CURVE_K Euler steps) on its checkpoints kept every 2000 steps
#     (every cell of the session keeps those then: ~0.9 GB each at `small`; none of them
#     comes back, their figures do). (Every trained cell records the chunk diagnostics of
#     its final checkpoint with its rows, flow's included: `paper_table.py`.)
# Settings (environment): BUDGET (gpu-pilot, the grid's budget since session 35), SEEDS (42),
# CELLS (flow,random; `data`: the demo dataset alone), JOBS (2), CURVE (0), CURVE_K (the
# curves' Euler step counts, "10 1"; empty: no curves, and no checkpoints kept along the
# way), CURVE_STEPS (the checkpoints the curves evaluate: all, or e.g. 4000,8000),
# GPU_TESTS (1: all GPU tests, 0: none, else a pytest -k expression), NOISE0 (1), LOG
# (runs/session), RUNS (the grid's runs, datasets and logs: runs/paper), CARRIED
# (.jaxcache), DEADLINE (seconds from the start: 0, none; else `paper_table.py
# --deadline-s`, which cuts the running cell furthest from done when the cells together
# would end past it, so the others do: set it to the device time left at the first call
# less ~120 s, for the machine's start and the last watch; once a reply gives the device
# time left, `deadline SECONDS` moves it to that less ~60 s).
# `$LOG/DONE` appears when all is finished. A `watch` with BUDGET unset reads the budget the
# session was started with ($LOG/budget), so later calls need not repeat it; so do
# `deadline SECONDS` and `cut CELLS SEEDS`, which asks the running grid to kill those
# cells (or not start them) and go on with the rest: killing a cell's process by a pattern
# of its name also kills the grid, whose command line names every cell (session 36 lost
# its results that way).
set -u
cd "$(dirname "$0")/.."
LOG=${LOG:-runs/session}
# A watch packs the started session's budget: the one it wrote, unless BUDGET says otherwise.
[[ ${1:-} == watch || ${1:-} == cut || ${1:-} == deadline ]] && [ -z "${BUDGET:-}" ] && [ -f "$LOG/budget" ] && BUDGET=$(cat "$LOG/budget")
BUDGET=${BUDGET:-gpu-pilot} SEEDS=${SEEDS:-42} CELLS=${CELLS:-flow,random} JOBS=${JOBS:-2}
CURVE=${CURVE:-0} CURVE_K=${CURVE_K-10 1} CURVE_STEPS=${CURVE_STEPS:-all} NOISE0=${NOISE0:-1}
GPU_TESTS=${GPU_TESTS:-1} DEADLINE=${DEADLINE:-0} RUNS=${RUNS:-runs/paper}
mkdir -p "$LOG"
data_log=$RUNS/logs/data-$BUDGET.log  # the demo dataset's (paper_table.py names it so)
cache=${DRIFTJAX_JAX_CACHE:-$HOME/.cache/driftjax/jax}
# The card's name as a folder name ("NVIDIA_H100_80GB_HBM3"; "cpu" without one): a compiled
# program serves only the card kind it was compiled for.
card_slug() {
  local name; name=$(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null | head -1)
  [ -n "$name" ] || name=cpu
  echo "$name" | tr -c 'A-Za-z0-9\n' '_'
}
# The demo generation's compiled programs carried from an earlier machine of this card's
# kind (`benchmarks/carried_programs.py keep` puts them in .jaxcache/<card>/; name that
# folder in the call's carry, for the card the call's kind is likeliest to get): copied into
# the cache before anything compiles, so the dataset's MJX rollouts (87-181 s to compile on a
# fresh H100 or H200) load instead.
carry_in() {
  local from=${CARRIED:-.jaxcache}/$(card_slug) n
  n=$(ls "$from"/*-cache 2>/dev/null | wc -l)
  [ "$n" -gt 0 ] || return 0
  mkdir -p "$cache" && cp -n "$from"/*-cache "$cache"/ && echo "carried $n compiled generation programs from $from into the cache"
}

if [ "${1:-}" = watch ]; then
  echo "watch: budget $BUDGET, log $LOG"
  end=$((SECONDS + ${2:-480}))
  # Back as soon as a cell is recorded, so its record reaches the caller even if the machine
  # is taken back during the next call (session 38 lost a cell that way, mid-watch).
  records() { cat "$LOG/paper_grid.jsonl" 2>/dev/null | wc -l; }
  seen=$(records)
  while [ $SECONDS -lt $end ] && [ ! -f "$LOG/DONE" ] && [ "$(records)" -le "$seen" ]; do sleep 10; done
  # Pack before printing: a reader that stops early (session 39 piped a watch through
  # `head`) kills this script at its next write, and nothing packed after that comes back.
  if [ -n "${OUT:-}" ]; then
    tar czf "$OUT/session.tgz" "$LOG" $(ls -d "$RUNS"/logs 2>/dev/null) \
      $(ls -d "$RUNS"/"$BUDGET"-*/metrics.jsonl "$RUNS"/"$BUDGET"-*/eval 2>/dev/null)
    # The cache entries the demo generation wrote, each named in its data log beside its
    # suite: packed (they do not compress) for `benchmarks/carried_programs.py keep`.
    manifest=$LOG/generation_programs.txt
    tr '\r' '\n' 2>/dev/null < "$data_log" |
      sed -n "s/^\([A-Za-z0-9_]*\)'s generation rollout compiled at [0-9]* s (cache entry \(.*\))$/\1 \2/p" > "$manifest"
    # Each suite's key, part by part (kept beside the programs: `carried_programs.py compare`).
    tr '\r' '\n' 2>/dev/null < "$data_log" | grep -a "'s generation cache key " > "$LOG/generation_keys.txt"
    if [ -s "$manifest" ]; then
      card_slug > "$LOG/card_slug"
      entries=$(cut -d' ' -f2- "$manifest" | tr ' ' '\n' | while read -r e; do [ -f "$cache/$e" ] && echo "$e"; done)
      [ -n "$entries" ] && tar cf "$OUT/generation_programs.tar" -C "$LOG" generation_programs.txt card_slug \
        $([ -s "$LOG/generation_keys.txt" ] && echo generation_keys.txt) -C "$cache" $entries
    fi
  fi
  cat "$LOG/card.txt" "$LOG/session.log" 2>/dev/null
  for f in "$LOG"/*.log "$RUNS"/logs/"$BUDGET"-*.log; do
    [ -f "$f" ] && { echo "== $f"; grep -v -i "warp\|cuda_timer" "$f" | tail -8; }
  done
  # The demo dataset's log: its compiles (each suite's and all four's) and each suite's
  # finished progress bar, without the bars' redraws.
  [ -f "$data_log" ] && { echo "== $data_log"; tr '\r' '\n' < "$data_log" | grep -a -i "compil\|not found\|100%|" |
    grep -v -i "warp\|cuda_timer" | awk '!seen[$0]++' | tail -12; }
  # Whether the carried programs loaded, and where one missed, which parts of its key differ.
  carried_dir=${CARRIED:-.jaxcache}/$(card_slug)
  [ -d "$carried_dir" ] && [ -f "$data_log" ] && grep -q -a "'s generation cache key " "$data_log" &&
    { echo "== carried programs"; python3 benchmarks/carried_programs.py compare "$carried_dir" "$data_log"; }
  nvidia-smi --query-gpu=name,utilization.gpu,memory.used --format=csv 2>/dev/null
  # How big the compiled programs are (whether carrying some to the next machine would fit
  # the 64 MiB a call carries): entries, total, the largest.
  cache=${DRIFTJAX_JAX_CACHE:-$HOME/.cache/driftjax/jax}
  [ -d "$cache" ] && echo "compilation cache $cache: $(ls "$cache" | wc -l) entries, $(du -sh "$cache" | cut -f1);" \
    "largest (bytes): $(ls -lS "$cache" | awk 'NR > 1 && NR <= 9 {printf "%s ", $5}')"
  [ -n "${OUT:-}" ] && ls -l "$OUT"
  exit 0
fi

if [ "${1:-}" = cut ]; then
  [ -n "${2:-}" ] && [ -n "${3:-}" ] || { echo "usage: gpu_session.sh cut CELLS SEEDS (comma-separated)" >&2; exit 2; }
  exec python3 benchmarks/paper_table.py cut --budget "$BUDGET" --runs-dir "$RUNS" --cells "$2" --seeds "$3"
fi

if [ "${1:-}" = carry-in ]; then
  carry_in
  exit 0
fi

if [ "${1:-}" = deadline ]; then
  [ -n "${2:-}" ] || { echo "usage: gpu_session.sh deadline SECONDS_FROM_NOW (0: none)" >&2; exit 2; }
  exec python3 benchmarks/paper_table.py deadline --budget "$BUDGET" --runs-dir "$RUNS" --in-s "$2"
fi

export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.18}
note() { echo "[$(date +%T)] $*" >> "$LOG/session.log"; }
# The card and the machine's driver: a program compiled on one card loads on another only
# where jax's key for it is the same, and the key hashes the backend's version.
{ nvidia-smi -L; nvidia-smi --query-gpu=driver_version,vbios_version,memory.total --format=csv,noheader; } \
  > "$LOG/card.txt" 2>&1
echo "$BUDGET" > "$LOG/budget"
note "start: budget $BUDGET, cells $CELLS, seeds $SEEDS, $JOBS at a time, deadline ${DEADLINE} s (0: none)"
carried=$(carry_in) && [ -n "$carried" ] && note "$carried"
if [ "$GPU_TESTS" != 0 ]; then
  only=(); [ "$GPU_TESTS" != 1 ] && only=(-k "$GPU_TESTS")
  (python3 -m pytest -q -m gpu ${only[@]+"${only[@]}"} tests/test_expert.py tests/test_evaluate.py > "$LOG/gpu-tests.log" 2>&1 \
    && note "gpu tests passed" || note "gpu tests FAILED") &
fi
if [ "$CELLS" = data ]; then
  # The demo dataset alone, for a machine with too little time for a cell (the sizing table's
  # 400-1,000-s row): it times the dataset's start and brings back the card's compiled
  # generation programs (a watch packs them) for `carried_programs.py keep`.
  mkdir -p "$RUNS/logs"
  (t=$SECONDS; python3 benchmarks/paper_table.py _data --budget "$BUDGET" --runs-dir "$RUNS" > "$data_log" 2>&1 \
    && note "dataset done in $((SECONDS - t)) s" || { note "dataset FAILED (see $data_log)"; exit 1; }) &
else
  python3 benchmarks/paper_table.py run --budget "$BUDGET" --runs-dir "$RUNS" --seeds "$SEEDS" --cells "$CELLS" --jobs "$JOBS" --deadline-s "$DEADLINE" \
    --keep-every "$([ "$CURVE" = 1 ] && [ -n "$CURVE_K" ] && echo 2000 || echo 0)" --results "$LOG/paper_grid.jsonl" > "$LOG/grid.log" 2>&1 &
fi
GRID=$!
if [[ ",$CELLS," == *,flow,* || $CELLS == all ]] && { [ "$CURVE" = 1 ] || [ "$NOISE0" = 1 ]; }; then
  first_seed=${SEEDS%%,*}
  run=$RUNS/$BUDGET-flow-s$first_seed
  read -r final suites episodes < <(python3 -c "import sys; sys.path.insert(0, 'benchmarks'); import paper_table as p; \
b = p.BUDGETS['$BUDGET']; print(b['overrides']['train.steps'], p.budget_suites('$BUDGET'), b['episodes_per_task'])")
  until [ -d "$run/checkpoints/$final" ] || ! kill -0 $GRID 2>/dev/null; do sleep 5; done
  if [ -d "$run/checkpoints/$final" ]; then
    note "flow trained; its extras start (noise-0 evaluation: NOISE0=$NOISE0, curves: CURVE=$CURVE)"
    (if [ "$NOISE0" = 1 ]; then
      for k in 10 5 1; do
        python3 -m driftjax.evaluate --checkpoint "$run" --suite "$suites" --num-steps $k --noise-scale 0 \
          --episodes-per-task "$episodes" --seed "$first_seed" --out "$LOG/eval-flow$k-noise0" \
          > "$LOG/eval-flow$k-noise0.log" 2>&1 && note "flow-$k at noise 0 done" || note "flow-$k at noise 0 FAILED"
      done
    fi
    if [ "$CURVE" = 1 ]; then
      for k in $CURVE_K; do
        python3 benchmarks/learning_curve.py --checkpoint "$run" --suite "$suites" --num-steps $k --episodes-per-task 10 \
          --steps "$CURVE_STEPS" \
          --seed "$first_seed" --out "$LOG/curve-flow$k" > "$LOG/curve-flow$k.log" 2>&1 \
          && note "curve flow-$k done" || note "curve flow-$k FAILED"
      done
    fi) &
  fi
fi
[ "$CELLS" = data ] || { wait $GRID && note "grid done" || note "grid: some cells failed (see $LOG/grid.log)"; }
wait
note "all done"
touch "$LOG/DONE"
