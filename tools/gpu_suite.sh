#!/usr/bin/env bash
# The CUDA half of the test suite plus the GPU benchmarks, for a machine with an NVIDIA GPU.
# Usage: bash tools/gpu_suite.sh OUT_DIR [STEP ...]   steps: tests run sanitize bench rows compare tiles overlap
# repeat long, or all (the default: tests run sanitize bench rows). docs/GPU.md: how to run it on a machine without a
# package index.
# run: the default scene through the command line, overlap off and on (OUT_DIR/room*_summary.json), each
# compared with the CPU's run (OUT_DIR/agree.txt).
# sanitize: compute-sanitizer memcheck and racecheck on SANITIZE_FRAMES (3) frames of the default scene.
# rows: tools/bench.py on the built-in scenes with exact and with Kinect-like depth at full settings (every
# frame, 50 iterations, every 8th frame held out), one OUT_DIR/<scene>.json each, for docs/results/; and on
# livingroom1 at 640x480 when a copy of ../shared/data/livingroom1 lies in .data/livingroom1 (an ignored
# folder: carry it to the GPU machine). ROWS_WIDTH=640 renders the built-in scenes at 640x480 instead of
# their default 160x120 (records named <scene>_640.json); ROWS_SCENES names fewer scenes (e.g. "room studio");
# ROWS_STRIDE=3 maps every 3rd frame (<scene>_640s3.json). Each record's held-out views, as 8-bit images, lie
# beside it (<name>.npz): `python tools/score.py --renders NAME.npz --into NAME.json` adds their LPIPS on a
# machine with its weights.
# compare (not in all): tools/bench.py on room (or the scenes in SCENES) with the code in BASE_TREE (a folder
# with an older commit's warpgs/, kernels/, scenes/ and tools/, e.g. from `git archive OLD warpgs kernels scenes
# tools | tar -C .base -xf -`, carried to the GPU machine) and with this checkout in turn, ROUNDS (2) times
# each, so that both run on one machine in one call: OUT_DIR/compare/<scene>_{base,head}<round>.json; then
# the head once more with --gpu-activity (OUT_DIR/compare/<scene>_activity.json, busy time per kernel, copy
# and memset). BASE_COMMIT names the older commit in its records.
# tiles (not in all): the rasterizer's tile edge, 16 against 8 pixels (TILES), on room through tools/bench.py
# (ROUNDS times each, in turn: OUT_DIR/tiles/room_t<tile>_<round>.json) and tools/bench_splat.py at 160x120
# and 1200x680 (OUT_DIR/tiles/splat_<width>_t<tile>.json).
# overlap (not in all): tools/bench.py on room with the mesh update in its own step and overlapped with the next
# frame's optimisation (--overlap), ROUNDS times each, in turn (OUT_DIR/overlap/room_{alone,overlap}<round>.json);
# BENCH_FLAGS adds options to every overlap and rows run (e.g. "--tile 8", "--set mapping.add_spacing=0.01").
# repeat (not in all): tools/bench.py on REPEAT_SCENE (room) at REPEAT_WIDTH (1200) pixels wide, REPEAT_FRAMES (20)
# frames, with REPEAT_FLAGS (none; e.g. --no-graphs), REPEATS (5) times, the first and third with an empty kernel
# cache (a fault that comes and goes, e.g. a race between streams, shows only in some runs): each run's exit status
# in OUT_DIR/repeat.txt, the logs of failed runs beside it. rows keeps the log of a failed run too.
# long (not in all): tools/long_scan.py on room at 1200x900 under the default settings (50 iterations, max_edge
# 0.1 m), LONG_FRAMES (2000) frames or LONG_SECONDS (540) seconds, whichever ends first: memory per frame in
# OUT_DIR/long_scan/memory.json and memory.png, for the question whether memory stays flat on a long scan.
# tests: TESTS names the test files to run (default: all of tests/).
# Without an installed warpgs it stages the package from this checkout (kernels/ and scenes/ as subpackages).
# Records name the checkout's commit; where the tree is a copy without its .git, set WARPGS_COMMIT to it.
set -uo pipefail
out=${1:?output folder}; shift
steps=" ${*:-all} "
wants() {  # wants STEP [all]: STEP was named, or "all" was and STEP is one of its steps
  [[ $steps == *" $1 "* ]] || [[ ${2:-} == all && $steps == *" all "* ]]
}
mkdir -p "$out"
# (tested from / : in the checkout `import warpgs` finds the source folder, but the tools run from tools/)
if ! (cd / && python3 -c "import warpgs.kernels" 2>/dev/null); then
  stage=$(mktemp -d)
  cp -r warpgs "$stage/" && cp -r kernels "$stage/warpgs/kernels" && cp -r scenes "$stage/warpgs/scenes"
  export PYTHONPATH="$stage:${PYTHONPATH:-}"
fi
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$out/gpu.txt"
if wants tests all; then
  # every test parametrized over devices, on cuda:0 only (the CPU half runs in CI)
  # (a failure's message and short traceback without the captured output: the whole log in OUT_DIR/tests.log)
  python3 -m pytest -q -p no:cacheprovider --tb=short --show-capture=no -k cuda ${TESTS:-tests} > "$out/tests.log" 2>&1
  tail -40 "$out/tests.log" | tee "$out/tests.txt"
fi
if wants run all; then
  # the default scene through the command line, the mesh update in its own step and overlapped with the next
  # frame's optimisation on a stream of its own (meshing.overlap)
  python3 -m warpgs.run scenes/room.yaml --device cuda:0 --out "$out/room" --no-progress 2>&1 | tail -8
  { cat scenes/room.yaml; printf 'meshing:\n  overlap: true\n'; } > "$out/room_overlap.yaml"
  python3 -m warpgs.run "$out/room_overlap.yaml" --device cuda:0 --out "$out/room_overlap" --no-progress 2>&1 | tail -8
  for run in room room_overlap; do cp "$out/$run/summary.json" "$out/${run}_summary.json" 2>/dev/null; done
  # each against the CPU's run of the default scene (docs/results/cpu/cli/room_summary.json, its commit in
  # docs/GPU.md), within the tolerances of tools/summaries_agree.py
  for run in room room_overlap; do
    python3 tools/summaries_agree.py docs/results/cpu/cli/room_summary.json "$out/$run/summary.json"
  done 2>&1 | tee "$out/agree.txt"
fi
if wants sanitize all; then
  # compute-sanitizer's memcheck and racecheck on a short run (its own output folder each; the reports'
  # last lines, "ERROR SUMMARY: 0 errors" when clean, in OUT_DIR/sanitize_<tool>.txt)
  for tool in memcheck racecheck; do
    compute-sanitizer --tool "$tool" --print-limit 20 python3 -m warpgs.run scenes/room.yaml --device cuda:0 \
      --max-frames "${SANITIZE_FRAMES:-3}" --out "$out/sanitize_$tool" --no-progress > "$out/sanitize_$tool.log" 2>&1
    tail -5 "$out/sanitize_$tool.log" | tee "$out/sanitize_$tool.txt"
    rm -rf "$out/sanitize_$tool"
  done
fi
if wants bench all; then
  export MAX_JOBS=16 TORCH_CUDA_ARCH_LIST=9.0
  python3 tools/bench_splat.py --device cuda:0 --gsplat --out "$out/bench_splat.json" 2>&1 | tail -20
  python3 tools/bench_mesh.py --device cuda:0 --surfels 1000000 2>&1 | tail -20 | tee "$out/bench_mesh.txt"
fi
if wants compare; then
  base=${BASE_TREE:?set BASE_TREE to the folder holding the older code}
  base_stage=$(mktemp -d)
  cp -r "$base/warpgs" "$base_stage/" && cp -r "$base/kernels" "$base_stage/warpgs/kernels" \
    && cp -r "$base/scenes" "$base_stage/warpgs/scenes"
  mkdir -p "$out/compare"
  for scene in ${SCENES:-room}; do
    for round in $(seq 1 "${ROUNDS:-2}"); do
      (cd "$base" && PYTHONPATH="$base_stage:${PYTHONPATH:-}" WARPGS_COMMIT=${BASE_COMMIT:-base} \
        python3 tools/bench.py --scene "$scene" --device cuda:0 --out "$out/compare/run" 2>&1 | tail -1)
      cp "$out/compare/run/bench.json" "$out/compare/${scene}_base$round.json"
      python3 tools/bench.py --scene "$scene" --device cuda:0 --out "$out/compare/run" 2>&1 | tail -1
      cp "$out/compare/run/bench.json" "$out/compare/${scene}_head$round.json"
    done
    python3 tools/bench.py --scene "$scene" --device cuda:0 --out "$out/compare/run" \
      --gpu-activity "$out/compare/${scene}_activity.json" 2>&1 | tail -1
  done
  rm -rf "$out/compare/run"
fi
if wants tiles; then
  mkdir -p "$out/tiles"
  for round in $(seq 1 "${ROUNDS:-2}"); do
    for tile in ${TILES:-16 8}; do
      python3 tools/bench.py --scene room --device cuda:0 --tile "$tile" --out "$out/tiles/run" 2>&1 | tail -1
      cp "$out/tiles/run/bench.json" "$out/tiles/room_t${tile}_$round.json"
    done
  done
  rm -rf "$out/tiles/run"
  for tile in ${TILES:-16 8}; do
    python3 tools/bench_splat.py --device cuda:0 --tile "$tile" --width 160 --height 120 --focal 130 \
      --sizes 50000 200000 --out "$out/tiles/splat_160_t$tile.json" 2>&1 | tail -2
    python3 tools/bench_splat.py --device cuda:0 --tile "$tile" --out "$out/tiles/splat_1200_t$tile.json" 2>&1 | tail -3
  done
fi
if wants overlap; then
  mkdir -p "$out/overlap"
  for round in $(seq 1 "${ROUNDS:-2}"); do
    for mode in alone overlap; do
      flag=""; [[ $mode == overlap ]] && flag=--overlap
      rm -f "$out/overlap/run/bench.json"  # a failed run must not pass the last one's record off as its own
      # shellcheck disable=SC2086  # BENCH_FLAGS holds several words, flag none or one
      python3 tools/bench.py --scene room --device cuda:0 ${BENCH_FLAGS:-} $flag --out "$out/overlap/run" 2>&1 | tail -1
      cp "$out/overlap/run/bench.json" "$out/overlap/room_$mode$round.json" || echo "overlap: $mode $round failed"
    done
  done
  rm -rf "$out/overlap/run"
fi
if wants repeat; then
  for i in $(seq 1 "${REPEATS:-5}"); do
    fresh=""
    [[ $i == 1 || $i == 3 ]] && fresh=$(mktemp -d)
    # shellcheck disable=SC2086  # REPEAT_FLAGS holds several words, flag none or one
    WARP_CACHE_PATH=${fresh:-${WARP_CACHE_PATH:-$HOME/.cache/warp}} python3 tools/bench.py \
      --scene "${REPEAT_SCENE:-room}" --width "${REPEAT_WIDTH:-1200}" --frames "${REPEAT_FRAMES:-20}" \
      ${REPEAT_FLAGS:-} --device cuda:0 --out "$out/repeat_run" > "$out/repeat_$i.log" 2>&1
    rc=$?
    [[ -n $fresh ]] && rm -rf "$fresh"
    echo "run $i: exit $rc" | tee -a "$out/repeat.txt"
    [[ $rc == 0 ]] && rm "$out/repeat_$i.log"
  done
  rm -rf "$out/repeat_run"
fi
if wants long; then
  python3 tools/long_scan.py --frames "${LONG_FRAMES:-2000}" --width 1200 --height 900 --iterations 50 \
    --max-edge 0.1 --device cuda:0 --max-seconds "${LONG_SECONDS:-540}" --out "$out/long_scan" 2>&1 | tail -3
fi
if wants rows all; then
  width=${ROWS_WIDTH:-} stride=${ROWS_STRIDE:-}
  scenes="${ROWS_SCENES:-room room_kinect studio studio_kinect}"
  [[ -d .data/livingroom1 ]] && scenes="$scenes .data/livingroom1"
  for scene in $scenes; do
    w=$width
    [[ $scene == .data/* ]] && w=640  # (a recording at its own size)
    name=$(basename "$scene")${w:+_$w}${stride:+s$stride}
    # shellcheck disable=SC2086  # BENCH_FLAGS holds several words
    if python3 tools/bench.py --scene "$scene" ${w:+--width $w} ${stride:+--stride $stride} --device cuda:0 \
      --holdout 8 --renders-8bit ${BENCH_FLAGS:-} --out "$out/rows/$name" > "$out/$name.log" 2>&1; then
      tail -2 "$out/$name.log" && rm "$out/$name.log"
      cp "$out/rows/$name/bench.json" "$out/$name.json"
      cp "$out/rows/$name/heldout.npz" "$out/$name.npz"
    else  # the log stays beside the records: where it stopped, and the Python stack that met the error
      echo "rows: $name failed, log in $name.log:" && grep -v "^frame" "$out/$name.log" | tail -25
    fi
  done
  rm -rf "$out/rows"
fi
