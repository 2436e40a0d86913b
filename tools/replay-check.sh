#!/usr/bin/env bash
# Records realtime runs and replays each one: a table of what each run went through (misses, holds, restarts,
# cycles decided otherwise than nominal), its trajectory hash, and whether `supervisor replay` found it identical,
# with the replay's speed. Exits 1 if any replay diverged.
#
#   tools/replay-check.sh [RUNS] [-- RUN ARGS...]
#
# Default: 10 runs of `supervisor run --inject kill:controller@3s --inject stall:observer@6s+40ms
# --inject nan:controller@9s` (the paper scenario, 20 s). Needs a release build (cargo build --release --workspace)
# and python3 (the binaries of $CARGO_TARGET_DIR when it is set). Writes into runs/replay-check-*/.
set -euo pipefail
cd "$(dirname "$0")/.."
runs=${1:-10}
shift || true
if [[ ${1:-} == -- ]]; then
    shift
    run_args=("$@")
else
    run_args=(--inject kill:controller@3s --inject stall:observer@6s+40ms --inject nan:controller@9s)
fi
bin=${CARGO_TARGET_DIR:-./target}/release/supervisor
[[ -x $bin ]] || { echo "replay-check: build first: cargo build --release --workspace" >&2; exit 2; }
root=runs/replay-check-$(date -u +%Y%m%d-%H%M%S)
mkdir -p "$root"
echo "replay-check: $runs runs of: supervisor run ${run_args[*]} (into $root)"
diverged=0
for i in $(seq "$runs"); do
    dir=$root/run-$i
    "$bin" run "${run_args[@]}" --out "$dir" >"$root/run-$i.log" 2>&1 || { echo "run $i failed: $root/run-$i.log" >&2; exit 1; }
    if ! "$bin" replay "$dir" >"$root/replay-$i.log" 2>&1; then
        diverged=$((diverged + 1))
    fi
done
python3 - "$root" "$runs" <<'PY'
import json, re, sys
root, runs = sys.argv[1], int(sys.argv[2])
print(f"| run | cycles | misses (stack) | holds | restarts | decided cycles | trajectory_sha256 | replay | cycles/s |")
print("|---|---|---|---|---|---|---|---|---|")
for i in range(1, runs + 1):
    s = json.load(open(f"{root}/run-{i}/summary.json"))
    log = open(f"{root}/replay-{i}.log").read()
    m = re.search(r"(\d+) cycles \((\d+) decided otherwise than nominal, (\d+) restores\), (\d+) cycles/s", log)
    decided, speed = (m.group(2), m.group(4)) if m else ("-", "-")
    if "identical  trajectory_sha256 " + s["trajectory_sha256"] in log:
        verdict = "identical"
    else:
        verdict = "DIVERGED: " + (log.strip().splitlines() or ["?"])[-1]
    restarts = sum(s["restarts"].values()) if isinstance(s["restarts"], dict) else sum(s["restarts"])
    print(f"| {i} | {s['records']} | {s['deadline_misses']} ({s['deadline_misses_stack']}) | {s['hold_cycles']} | "
          f"{restarts} | {decided} | {s['trajectory_sha256']} | {verdict} | {speed} |")
PY
[[ $diverged -eq 0 ]] || { echo "replay-check: $diverged of $runs replays diverged" >&2; exit 1; }
