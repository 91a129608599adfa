#!/bin/bash
# One GPU session's measurements, in the order benchmarks/README.md gives, within a time budget.
#
#   STEPS="suite af afc prof gpu refine" BUDGET=560 OUT=results/ bash benchmarks/gpu_session.sh
#
# Run from the repository root on the GPU machine. WHEELS (default .whl/) may hold wheels the machine's image
# lacks (tomli_w, beartype, mujoco, mujoco-mjx); they are installed into /tmp/site without dependencies.
# Each step's output goes to $OUT/<step>.txt; a step starts only while at least 20 s of BUDGET (seconds, from
# the start) are left, and is cut at the budget.
#   suite    the test suite, 6 workers sharing the card (SUITE: the test paths, default tests)
#   af       bench_autofocus 300 x 1080^2, the sharpness and the default search, compilation cache off
#   afc      the same twice with one persistent compilation cache: the second run is a fresh process's first
#            call with the cache filled (the command line's case after its first run)
#   afl      the default (layers) search alone: a fresh process's first call without a compilation cache, then
#            twice with one cache (the second run: the first call with the cache filled)
#   first    bench_first_call.py: integrate's first call in a fresh process, cache off, then twice with one cache
#   afprof   bench_autofocus.py --only layers --profile at 300 x 1080^2: cProfile of one warm default search
#   compiles compile_log.py over the first call of `af` (every compilation and its seconds)
#   prof     profile_gpu_call.py (one integrate call step by step; PROF_S caps its seconds)
#   gpu      bench_gpu.py (integrate, kernel, focal stack, half-sphere against PyTorch grid_sample)
#   refine   bench_refine 300 x 1080^2 with its stage lines
#   refine30 bench_refine 30 x 512^2
#   refmed   bench_refine 300 x 1080^2 with the median template (its cost against `refine`'s mean)
#   triton   tests/test_integrate_triton.py and bench_triton.py (the Triton kernel against the Pallas one; the
#            jax-triton wheel that fits the machine's triton is the one installed)
set -u
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
T0=$(date +%s)
left() { echo $(( ${BUDGET:-560} - ($(date +%s) - T0) )); }
cap() { local l; l=$(left); [ "$l" -gt "$1" ] && echo "$1" || echo $((l - 5)); }
# cached NAME SECONDS SCRIPT ARGS...: the script twice with one fresh persistent compilation cache, each run
# capped at SECONDS, into $OUT/NAME1.txt and NAME2.txt (the second: a fresh process with the cache filled)
cached() {
  local name=$1 secs=$2; shift 2
  rm -rf "/tmp/peeropt-jcc-$name"
  for i in 1 2; do
    timeout "$(cap "$secs")" python3 "$@" --compile-cache "/tmp/peeropt-jcc-$name" 2>&1 | grep -v Warning \
      | tee "$OUT/$name$i.txt"
  done
}
echo "== env"; nvidia-smi -L
python3 -c "import jax, numpy; print(jax.__version__, jax.devices(), numpy.__version__)"
WHEELS=${WHEELS:-.whl}
# jax-triton 0.4.1 ($WHEELS/alt/) needs triton >= 3.7 (and jax >= 0.11), 0.3.1 triton >= 3.6: install the one
# that fits the machine's triton (the `triton` step's kernel; the wheels on disk stay as they are).
TV=$(python3 -c "import triton; print(triton.__version__)" 2>/dev/null); echo "triton ${TV:-not installed}"
LIST=$(ls "$WHEELS"/*.whl 2>/dev/null)
case $TV in 3.[7-9]*|3.[1-9][0-9]*) if ls "$WHEELS"/alt/jax_triton-0.4*.whl >/dev/null 2>&1; then
  LIST="$(echo "$LIST" | grep -v '/jax_triton-') $(ls "$WHEELS"/alt/jax_triton-0.4*.whl)"; fi ;; esac
if [ -n "$LIST" ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site \
    $LIST && export PYTHONPATH=/tmp/site:$PWD
else
  export PYTHONPATH=$PWD
fi
python3 -c "import peeropt" || exit 3
AF="benchmarks/bench_autofocus.py --repeat 3 --images 300 --size 1080 --only sharpness layers"
for s in ${STEPS:-suite af afc prof refine}; do
  L=$(left); [ "$L" -lt 20 ] && { echo "== skip $s (left $L s)"; continue; }
  echo "== $s (left $L s) $(date +%T)"
  case $s in
    triton) timeout "$(cap 150)" python3 -m pytest -q -p no:cacheprovider --tb=short tests/test_integrate_triton.py \
              2>&1 | tail -40 | tee "$OUT/triton_tests.txt"
            timeout "$(cap 200)" python3 benchmarks/bench_triton.py --repeat 20 --rounds 5 2>&1 | grep -v Warning \
              | tee "$OUT/triton.txt" ;;
    suite) timeout $((L - 5)) python3 -m pytest -q -n 6 -p no:cacheprovider ${SUITE:-tests} 2>&1 | tail -40 | tee "$OUT/suite.txt" ;;
    af) timeout $((L - 5)) python3 $AF 2>&1 | grep -v Warning | tee "$OUT/af.txt" ;;
    afc) cached afc 200 $AF ;;
    afl) AFL="benchmarks/bench_autofocus.py --repeat 3 --images 300 --size 1080 --only layers"
         timeout "$(cap 150)" python3 $AFL 2>&1 | grep -v Warning | tee "$OUT/afl0.txt"
         cached afl 150 $AFL ;;
    first) timeout "$(cap 120)" python3 benchmarks/bench_first_call.py 2>&1 | tee "$OUT/first0.txt"
           cached first 120 benchmarks/bench_first_call.py ;;
    afprof) timeout "$(cap 120)" python3 benchmarks/bench_autofocus.py --repeat 2 --images 300 --size 1080 \
              --only layers --profile 2>&1 | grep -v Warning | head -90 | tee "$OUT/afprof.txt" ;;
    compiles) timeout "$(cap 200)" python3 benchmarks/compile_log.py --dump-every 0 --min-seconds 0.3 $AF 2>&1 \
                | grep -v Warning | tee "$OUT/compiles.txt" ;;
    prof) timeout "$(cap ${PROF_S:-600})" python3 benchmarks/profile_gpu_call.py --repeat 10 2>&1 | tee "$OUT/prof.txt" ;;
    gpu) timeout $((L - 5)) python3 benchmarks/bench_gpu.py --repeat 10 2>&1 | tee "$OUT/gpu.txt" ;;
    refine) timeout "$(cap 250)" python3 benchmarks/bench_refine.py --images 300 --size 1080 --repeat 1 2>&1 \
              | tee "$OUT/refine.txt" ;;
    refine30) timeout "$(cap 100)" python3 benchmarks/bench_refine.py --images 30 --size 512 --repeat 1 2>&1 \
                | tee "$OUT/refine30.txt" ;;
    refmed) timeout "$(cap 250)" python3 benchmarks/bench_refine.py --images 300 --size 1080 --repeat 1 \
              --template median 2>&1 | tee "$OUT/refmed.txt" ;;
    *) echo "unknown step $s" ;;
  esac
done
echo "== done $(date +%T), $(( $(date +%s) - T0 )) s"
