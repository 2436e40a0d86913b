#!/usr/bin/env bash
# End to end: the Rust stack with MuJoCo as its plant (mujoco_plant.py in place of plant-proc).
#
#   examples/mujoco/run.sh [--scenario NAME|FILE] [--mode realtime|lockstep] [--duration S] [other `supervisor run` arguments]
#
# NAME is a shipped scenario (paper, tuned, panda, ur5, fig12: control-scenario/scenarios/NAME.toml); default panda.
# Creates examples/mujoco/.venv with mujoco and iceoryx2 (pinned below) if needed, builds the Rust binaries if the
# supervisor is missing, starts `supervisor run --scenario F --duration S --mode M --external plant ...` in the
# background (its output to a log), waits for its "external plant: connect with ..." line, starts mujoco_plant.py
# with those arguments, waits for the supervisor, and exits with the supervisor's status. Progress goes to stderr;
# the very last line on stdout is the run's output folder.
#
# Environment: SUPERVISOR (default: $CARGO_TARGET_DIR or the repository's target/, then release/supervisor),
# PYTHON (the interpreter that makes the venv, default python3; 3.11 or later), CONNECT_TIMEOUT_S (default 120),
# PLANT_ARGS (more arguments for mujoco_plant.py; in realtime the default is "--fifo-priority 83 --core 1", the
# priority and core the stack gives its own plant-proc: without them the stack's processes preempt the plant on
# two cores and its commands miss their deadlines; PLANT_ARGS= runs it without), VENV_ONLY=1 (make the venv and
# exit).
set -uo pipefail

MUJOCO_VERSION=4.2.0
ICEORYX2_VERSION=0.10.0

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REPO="$(cd "$HERE/../.." && pwd)"
VENV="$HERE/.venv"
MODE=realtime
DURATION=5
SCENARIO=panda
PASS=()

while [ $# -gt 0 ]; do
    case "$1" in
        --mode) MODE="${2:?--mode needs a value}"; shift 2 ;;
        --mode=*) MODE="${1#--mode=}"; shift ;;
        --duration) DURATION="${2:?--duration needs a value}"; shift 2 ;;
        --duration=*) DURATION="${1#--duration=}"; shift ;;
        --scenario) SCENARIO="${2:?--scenario needs a value}"; shift 2 ;;
        --scenario=*) SCENARIO="${1#--scenario=}"; shift ;;
        *) PASS+=("$1"); shift ;;
    esac
done
case "$MODE" in realtime|lockstep) ;; *) echo "run.sh: --mode is realtime or lockstep, not '$MODE'" >&2; exit 2 ;; esac
if [ "$MODE" = realtime ]; then
    PLANT_ARGS="${PLANT_ARGS---fifo-priority 83 --core 1}"
fi
if [ ! -e "$SCENARIO" ] && [ -f "$REPO/control-scenario/scenarios/$SCENARIO.toml" ]; then
    SCENARIO="$REPO/control-scenario/scenarios/$SCENARIO.toml"
fi
[ -f "$SCENARIO" ] || { echo "run.sh: --scenario $SCENARIO: no such file or shipped scenario" >&2; exit 2; }

say() { echo "run.sh: $*" >&2; }

# 1. the venv with MuJoCo and the iceoryx2 binding
if [ ! -x "$VENV/bin/python" ]; then
    say "creating $VENV"
    "${PYTHON:-python3}" -m venv "$VENV" || { say "cannot create the venv"; exit 2; }
fi
"$VENV/bin/python" -c 'import sys; sys.exit(sys.version_info < (3, 11))' || { say "the plant needs Python 3.11 (tomllib)"; exit 2; }
if ! "$VENV/bin/python" - "$MUJOCO_VERSION" "$ICEORYX2_VERSION" 2>/dev/null <<'EOF'
import sys, importlib.metadata as m
sys.exit(m.version("mujoco") != sys.argv[1] or m.version("iceoryx2") != sys.argv[2])
EOF
then
    say "installing mujoco==$MUJOCO_VERSION iceoryx2==$ICEORYX2_VERSION into $VENV"
    "$VENV/bin/pip" install --quiet "mujoco==$MUJOCO_VERSION" "iceoryx2==$ICEORYX2_VERSION" >&2 \
        || { say "pip install mujoco==$MUJOCO_VERSION iceoryx2==$ICEORYX2_VERSION failed"; exit 2; }
fi
[ "${VENV_ONLY:-0}" = 1 ] && { say "venv ready: $VENV"; exit 0; }

# 2. the Rust binaries
TARGET_DIR="${CARGO_TARGET_DIR:-$REPO/target}"
SUPERVISOR="${SUPERVISOR:-$TARGET_DIR/release/supervisor}"
if [ ! -x "$SUPERVISOR" ]; then
    say "$SUPERVISOR is missing: cargo build --release --workspace --locked (several minutes)"
    (cd "$REPO" && cargo build --release --workspace --locked >&2) || { say "cargo build failed"; exit 2; }
fi

# 3. the supervisor, in the background
LOGDIR="$(mktemp -d /tmp/mujoco-run.XXXXXX)"
SUP_LOG="$LOGDIR/supervisor.log"
PLANT_LOG="$LOGDIR/plant.log"
ARGS=(run --scenario "$SCENARIO" --duration "$DURATION" --mode "$MODE" --external plant "${PASS[@]}")
say "starting $SUPERVISOR ${ARGS[*]} (log: $SUP_LOG)"
"$SUPERVISOR" "${ARGS[@]}" >"$SUP_LOG" 2>&1 &
SUP=$!
PLANT=

stop_all() {
    say "stopping"
    [ -n "$PLANT" ] && kill -INT "$PLANT" 2>/dev/null
    kill -INT "$SUP" 2>/dev/null
}
trap 'stop_all' INT TERM

# 4. the line that says how to connect
LINE=
DEADLINE=$(( $(date +%s) + ${CONNECT_TIMEOUT_S:-120} ))
while [ -z "$LINE" ]; do
    LINE="$(grep -m1 '^external plant: connect with ' "$SUP_LOG" 2>/dev/null || true)"
    [ -n "$LINE" ] && break
    if ! kill -0 "$SUP" 2>/dev/null; then
        wait "$SUP"; STATUS=$?
        say "the supervisor exited with status $STATUS before it said how to connect; its log:"
        tail -n 30 "$SUP_LOG" >&2
        exit "$STATUS"
    fi
    if [ "$(date +%s)" -ge "$DEADLINE" ]; then
        say "no connect line after ${CONNECT_TIMEOUT_S:-120} s; stopping the supervisor; its log:"
        tail -n 30 "$SUP_LOG" >&2
        kill -INT "$SUP" 2>/dev/null; wait "$SUP"
        exit 1
    fi
    sleep 0.05
done
read -r -a CONNECT <<<"${LINE#external plant: connect with }"
say "connecting: mujoco_plant.py ${CONNECT[*]} ${PLANT_ARGS:-}(log: $PLANT_LOG)"

# 5. the plant (exec'd by the interpreter itself: the process that creates the node is the one adopted)
read -r -a EXTRA <<<"${PLANT_ARGS:-}"
"$VENV/bin/python" "$HERE/mujoco_plant.py" "${CONNECT[@]}" --supervisor-bin "$SUPERVISOR" "${EXTRA[@]}" \
    2>"$PLANT_LOG" </dev/null &
PLANT=$!

# 6. the end of the run
while :; do
    wait "$SUP"; STATUS=$?
    kill -0 "$SUP" 2>/dev/null || break  # else the wait was cut short by a signal (trap above)
done
# the plant exits on FINAL (or the supervisor's end); give it a moment, then stop it
for _ in $(seq 1 50); do kill -0 "$PLANT" 2>/dev/null || break; sleep 0.1; done
if kill -0 "$PLANT" 2>/dev/null; then
    say "mujoco_plant.py still running: SIGINT"
    kill -INT "$PLANT" 2>/dev/null
    for _ in $(seq 1 30); do kill -0 "$PLANT" 2>/dev/null || break; sleep 0.1; done
    kill -KILL "$PLANT" 2>/dev/null
fi
wait "$PLANT"; PLANT_STATUS=$?
trap - INT TERM

grep "^mujoco_plant.py: " "$PLANT_LOG" | tail -n 5 >&2
[ "$PLANT_STATUS" = 0 ] || say "mujoco_plant.py exited with status $PLANT_STATUS"
DIR="$(sed -n 's/^wrote \(.*\) (telemetry\.csv.*$/\1/p' "$SUP_LOG" | tail -n 1)"
if [ -n "$DIR" ] && [ -d "$DIR" ]; then
    mkdir -p "$DIR/logs"
    cp "$SUP_LOG" "$DIR/logs/supervisor-output.log"
    cp "$PLANT_LOG" "$DIR/logs/mujoco-plant.log"
    rm -rf "$LOGDIR"
    grep -E '^(cycles|dropped samples|budget):' "$DIR/logs/supervisor-output.log" >&2
    say "supervisor exited with status $STATUS"
    echo "$DIR"
else
    say "supervisor exited with status $STATUS and named no run folder; logs in $LOGDIR:"
    tail -n 20 "$SUP_LOG" >&2
    echo "$LOGDIR"
fi
exit "$STATUS"
