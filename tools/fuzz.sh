#!/usr/bin/env bash
# Coverage-guided fuzzing of every decoder and validator the outside world
# reaches (fuzz/fuzz_targets), with libFuzzer on the stable toolchain:
# SanitizerCoverage through -C passes/-C llvm-args (what cargo-fuzz passes,
# without its nightly-only sanitizer flags).
#
#   tools/fuzz.sh SECONDS [TARGET...]
#
# Runs each target for SECONDS from its seeds (fuzz/seeds/<target>/, made by
# the library: tests/fuzz_seeds.rs), the corpus it grew before and the
# committed regression inputs
# (fuzz/regressions/<target>/, each a crash found once); fails on any crash,
# leaving the input under fuzz/artifacts/<target>/. Prints one line per
# target: executions, coverage (edges, features) and corpus size.
set -euo pipefail
cd "$(dirname "$0")/.."
SECONDS_PER_TARGET="${1:?usage: tools/fuzz.sh SECONDS [TARGET...]}"
shift
TARGETS=("$@")
if [ ${#TARGETS[@]} -eq 0 ]; then
  TARGETS=(grpc_frames grpc_bytes json_bodies mot_text service_toml model_contract image_header checkpoint)
fi
export RUSTFLAGS="-Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-level=4 \
-Cllvm-args=-sanitizer-coverage-inline-8bit-counters -Cllvm-args=-sanitizer-coverage-pc-table \
-Cllvm-args=-sanitizer-coverage-trace-compares --cfg fuzzing"
# The fuzz build's own target dir: its flags differ from the project's.
export CARGO_TARGET_DIR="$PWD/fuzz/target"
# An explicit target keeps RUSTFLAGS off build scripts and proc macros,
# which run on the host without libFuzzer linked in.
HOST=$(rustc -vV | sed -n 's/^host: //p')
(cd fuzz && cargo build --release --locked --bins --target "$HOST")
BIN="$CARGO_TARGET_DIR/$HOST/release"
printf '%-16s %12s %10s %8s %8s %8s\n' target executions exec/s edges features corpus
status=0
for t in "${TARGETS[@]}"; do
  mkdir -p "fuzz/corpus/$t" "fuzz/seeds/$t" "fuzz/regressions/$t" "fuzz/artifacts/$t"
  log="fuzz/artifacts/$t/last.log"
  # New inputs go to the first directory (the grown corpus, not committed);
  # the seeds (tests/fuzz_seeds.rs makes them) and regressions are read.
  if ! "$BIN/$t" "fuzz/corpus/$t" "fuzz/seeds/$t" "fuzz/regressions/$t" \
      -max_total_time="$SECONDS_PER_TARGET" -rss_limit_mb=1024 -max_len=65536 -timeout=10 \
      -print_final_stats=1 -artifact_prefix="fuzz/artifacts/$t/" >"$log" 2>&1; then
    echo "$t: CRASH (see $log and fuzz/artifacts/$t/)" >&2
    tail -40 "$log" >&2
    status=1
    continue
  fi
  execs=$(grep -o 'stat::number_of_executed_units: [0-9]*' "$log" | awk '{print $2}')
  rate=$((execs / SECONDS_PER_TARGET))
  last=$(grep -E '^#[0-9]+' "$log" | tail -1)
  cov=$(sed -n 's/.* cov: \([0-9]*\).*/\1/p' <<<"$last")
  ft=$(sed -n 's/.* ft: \([0-9]*\).*/\1/p' <<<"$last")
  corp=$(sed -n 's/.* corp: \([0-9]*\).*/\1/p' <<<"$last")
  printf '%-16s %12s %10s %8s %8s %8s\n' "$t" "$execs" "$rate" "$cov" "$ft" "$corp"
done
exit $status
