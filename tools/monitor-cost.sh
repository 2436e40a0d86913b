#!/usr/bin/env bash
# What watching a run costs the stack: realtime runs of the same scenario and length with nothing attached,
# with `supervisor monitor` (the terminal UI, in a detached tmux session) attached for the whole run, and with
# the Zenoh bridge plus `supervisor monitor --zenoh` attached. The three are interleaved ROUNDS times, so that
# the VM's drifting noise falls on each alike, and one table of the end-to-end latency, misses and holds is
# printed from each run's summary.json.
#
#   tools/monitor-cost.sh [SECONDS] [ROUNDS] [SCENARIO]     default: 60 2 panda
#
# Needs a release build (cargo build --release --workspace), tmux and python3. Writes into runs/monitor-cost-*/.
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=${1:-60}
rounds=${2:-2}
scenario=${3:-panda}
bin=./target/release/supervisor
for tool in tmux python3; do
    command -v "$tool" >/dev/null || { echo "monitor-cost: $tool is needed" >&2; exit 2; }
done
[[ -x $bin && -x ./target/release/stack-bridge ]] || {
    echo "monitor-cost: build first: cargo build --release --workspace" >&2
    exit 2
}
root=runs/monitor-cost-$(date -u +%Y%m%d-%H%M%S)
mkdir -p "$root"
socket=monitor-cost-$$
trap 'tmux -L "$socket" kill-server 2>/dev/null || true' EXIT

# Waits until the run folder has a status.json that says running (the monitor can then attach).
wait_running() {
    for _ in $(seq 200); do
        grep -q '"state": *"running"' "$1/status.json" 2>/dev/null && return 0
        sleep 0.1
    done
    echo "monitor-cost: $1 did not start" >&2
    return 1
}

# run LABEL WATCHER: one run; WATCHER is none, local or zenoh.
run() {
    local out=$root/$1 watcher=$2 extra=()
    local port=$((20000 + RANDOM % 20000))
    [[ $watcher == zenoh ]] && extra=(--zenoh "tcp/127.0.0.1:$port")
    "$bin" run --scenario "$scenario" --duration "$seconds" --out "$out" "${extra[@]}" >"$out.log" 2>&1 &
    local pid=$!
    if [[ $watcher != none ]]; then
        wait_running "$out"
        local monitor="'$bin' monitor '$out'"
        [[ $watcher == zenoh ]] && monitor="'$bin' monitor --zenoh tcp/127.0.0.1:$port"
        tmux -L "$socket" -f /dev/null new-session -d -s "$1" -x 160 -y 50 "$monitor 2>'$out.monitor.log'"
    fi
    wait "$pid"
    tmux -L "$socket" kill-session -t "$1" 2>/dev/null || true
    echo "$1 done"
}

for round in $(seq "$rounds"); do
    for watcher in none local zenoh; do
        run "$watcher-$round" "$watcher"
    done
done

python3 - "$root" <<'EOF'
import json, pathlib, sys
root = pathlib.Path(sys.argv[1])
print(f"{'run':<10} {'cycles':>7} {'e2e p50':>8} {'p99':>8} {'p99.9':>8} {'max':>9} {'misses':>7} {'stack':>6} {'holds':>6} {'lost':>5}")
for run in sorted(p for p in root.iterdir() if p.is_dir()):
    s = json.loads((run / "summary.json").read_text())
    e = s["latency_us"]["end_to_end"]
    print(f"{run.name:<10} {s['records']:>7} {e['p50']:>8.1f} {e['p99']:>8.1f} {e['p99_9']:>8.1f} {e['max']:>9.1f} "
          f"{s['deadline_misses']:>7} {s['deadline_misses_stack']:>6} {s['hold_cycles']:>6} {s['lost_cycles']:>5}")
EOF
echo "runs in $root"
