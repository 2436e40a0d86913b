#!/usr/bin/env bash
# End to end: the Rust stack with the Python controller in place of controller-proc.
#
#   examples/python/run.sh [--mode realtime|lockstep] [--duration S] [other `supervisor run` arguments]
#
# Creates examples/python/.venv with iceoryx2==0.10.0 if needed, builds the Rust binaries if the supervisor is
# missing, starts `supervisor run --preset paper --duration S --mode M --external controller ...` in the
# background (its output to a log), waits for its "external controller: connect with ..." line, starts
# controller.py with those arguments, waits for the supervisor, and exits with the supervisor's status. Progress
# goes to stderr; the very last line on stdout is the run's output folder.
#
# Environment: SUPERVISOR (default: $CARGO_TARGET_DIR or the repository's target/, then release/supervisor),
# PYTHON (the interpreter that makes the venv, default python3; 3.11 or later), CONNECT_TIMEOUT_S (default 120),
# CONTROLLER_ARGS (more arguments for controller.py, e.g. "--fifo-priority 81 --core 1 --use-estimate").
set -uo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REPO="$(cd "$HERE/../.." && pwd)"
VENV="$HERE/.venv"
MODE=realtime
DURATION=5
PASS=()
HAVE_PRESET=0

while [ $# -gt 0 ]; do
    case "$1" in
        --mode) MODE="${2:?--mode needs a value}"; shift 2 ;;
        --mode=*) MODE="${1#--mode=}"; shift ;;
        --duration) DURATION="${2:?--duration needs a value}"; shift 2 ;;
        --duration=*) DURATION="${1#--duration=}"; shift ;;
        --preset|--preset=*) HAVE_PRESET=1; PASS+=("$1"); shift ;;
        *) PASS+=("$1"); shift ;;
    esac
done
case "$MODE" in realtime|lockstep) ;; *) echo "run.sh: --mode is realtime or lockstep, not '$MODE'" >&2; exit 2 ;; esac

say() { echo "run.sh: $*" >&2; }

# 1. the venv with the iceoryx2 binding
if [ ! -x "$VENV/bin/python" ]; then
    say "creating $VENV"
    "${PYTHON:-python3}" -m venv "$VENV" || { say "cannot create the venv"; exit 2; }
fi
if ! "$VENV/bin/python" -c 'import sys, importlib.metadata as m; sys.exit(m.version("iceoryx2") != "0.10.0")' 2>/dev/null; then
    say "installing iceoryx2==0.10.0 into $VENV"
    "$VENV/bin/pip" install --quiet iceoryx2==0.10.0 >&2 || { say "pip install iceoryx2==0.10.0 failed"; exit 2; }
fi
"$VENV/bin/python" -c 'import sys; sys.exit(sys.version_info < (3, 11))' || { say "controller.py needs Python 3.11 (tomllib)"; exit 2; }

# 2. the Rust binaries
TARGET_DIR="${CARGO_TARGET_DIR:-$REPO/target}"
SUPERVISOR="${SUPERVISOR:-$TARGET_DIR/release/supervisor}"
if [ ! -x "$SUPERVISOR" ]; then
    say "$SUPERVISOR is missing: cargo build --release --locked (several minutes)"
    (cd "$REPO" && cargo build --release --locked >&2) || { say "cargo build failed"; exit 2; }
fi

# 3. the supervisor, in the background
LOGDIR="$(mktemp -d /tmp/pyctl-run.XXXXXX)"
SUP_LOG="$LOGDIR/supervisor.log"
CTL_LOG="$LOGDIR/controller.log"
ARGS=(run)
[ "$HAVE_PRESET" = 1 ] || ARGS+=(--preset paper)
ARGS+=(--duration "$DURATION" --mode "$MODE" --external controller "${PASS[@]}")
say "starting $SUPERVISOR ${ARGS[*]} (log: $SUP_LOG)"
"$SUPERVISOR" "${ARGS[@]}" >"$SUP_LOG" 2>&1 &
SUP=$!
CTL=

stop_all() {
    say "stopping"
    [ -n "$CTL" ] && kill -INT "$CTL" 2>/dev/null
    kill -INT "$SUP" 2>/dev/null
}
trap 'stop_all' INT TERM

# 4. the line that says how to connect
LINE=
DEADLINE=$(( $(date +%s) + ${CONNECT_TIMEOUT_S:-120} ))
while [ -z "$LINE" ]; do
    LINE="$(grep -m1 '^external controller: connect with ' "$SUP_LOG" 2>/dev/null || true)"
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
read -r -a CONNECT <<<"${LINE#external controller: connect with }"
say "connecting: controller.py ${CONNECT[*]} ${CONTROLLER_ARGS:-}(log: $CTL_LOG)"

# 5. the controller
read -r -a EXTRA <<<"${CONTROLLER_ARGS:-}"
"$VENV/bin/python" "$HERE/controller.py" "${CONNECT[@]}" "${EXTRA[@]}" 2>"$CTL_LOG" </dev/null &
CTL=$!

# 6. the end of the run
while :; do
    wait "$SUP"; STATUS=$?
    kill -0 "$SUP" 2>/dev/null || break  # else the wait was cut short by a signal (trap above)
done
# the controller exits on FINAL (or the supervisor's SIGINT); give it a moment, then stop it
for _ in $(seq 1 50); do kill -0 "$CTL" 2>/dev/null || break; sleep 0.1; done
if kill -0 "$CTL" 2>/dev/null; then
    say "controller.py still running: SIGINT"
    kill -INT "$CTL" 2>/dev/null
    for _ in $(seq 1 30); do kill -0 "$CTL" 2>/dev/null || break; sleep 0.1; done
    kill -KILL "$CTL" 2>/dev/null
fi
wait "$CTL"; CTL_STATUS=$?
trap - INT TERM

tail -n 3 "$CTL_LOG" >&2
[ "$CTL_STATUS" = 0 ] || say "controller.py exited with status $CTL_STATUS"
DIR="$(sed -n 's/^wrote \(.*\) (telemetry\.csv.*$/\1/p' "$SUP_LOG" | tail -n 1)"
if [ -n "$DIR" ] && [ -d "$DIR" ]; then
    mkdir -p "$DIR/logs"
    cp "$SUP_LOG" "$DIR/logs/supervisor-output.log"
    cp "$CTL_LOG" "$DIR/logs/python-controller.log"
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
