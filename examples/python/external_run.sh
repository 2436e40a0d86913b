# The part of an end-to-end run that is the same for every external process, sourced by examples/python/run.sh
# and examples/mujoco/run.sh after they set SUPERVISOR and define `say`:
#
#   start_supervisor LOGDIR ARGS...     `supervisor ARGS...` in the background, its output to LOGDIR/supervisor.log
#   await_connect_line KIND             waits for "external KIND: connect with ..." and sets CONNECT to its arguments
#   start_external COMMAND...           the external process, its stderr to $EXT_LOG (set by the caller)
#   finish_run NAME LOG_NAME LINES      waits for the supervisor, then the process; copies both logs into the run
#                                       folder as logs/supervisor-output.log and logs/LOG_NAME, prints the
#                                       process's last LINES lines of its log (or the lines an EXT_LOG_FILTER
#                                       grep pattern keeps) and the run folder on stdout; exits with the
#                                       supervisor's status
# shellcheck shell=bash

SUP=
EXT=

start_supervisor() {
    LOGDIR="$1"
    shift
    SUP_LOG="$LOGDIR/supervisor.log"
    say "starting $SUPERVISOR $* (log: $SUP_LOG)"
    "$SUPERVISOR" "$@" >"$SUP_LOG" 2>&1 &
    SUP=$!
    trap 'stop_all' INT TERM
}

stop_all() {
    say "stopping"
    [ -n "$EXT" ] && kill -INT "$EXT" 2>/dev/null
    kill -INT "$SUP" 2>/dev/null
}

await_connect_line() {
    local kind="$1" line="" deadline status
    deadline=$(( $(date +%s) + ${CONNECT_TIMEOUT_S:-120} ))
    while [ -z "$line" ]; do
        line="$(grep -m1 "^external $kind: connect with " "$SUP_LOG" 2>/dev/null || true)"
        [ -n "$line" ] && break
        if ! kill -0 "$SUP" 2>/dev/null; then
            wait "$SUP"; status=$?
            say "the supervisor exited with status $status before it said how to connect; its log:"
            tail -n 30 "$SUP_LOG" >&2
            exit "$status"
        fi
        if [ "$(date +%s)" -ge "$deadline" ]; then
            say "no connect line after ${CONNECT_TIMEOUT_S:-120} s; stopping the supervisor; its log:"
            tail -n 30 "$SUP_LOG" >&2
            kill -INT "$SUP" 2>/dev/null; wait "$SUP"
            exit 1
        fi
        sleep 0.05
    done
    read -r -a CONNECT <<<"${line#"external $kind: connect with "}"
}

start_external() {
    "$@" 2>"$EXT_LOG" </dev/null &
    EXT=$!
}

finish_run() {
    local name="$1" log_name="$2" lines="$3" status ext_status dir
    while :; do
        wait "$SUP"; status=$?
        kill -0 "$SUP" 2>/dev/null || break  # else the wait was cut short by a signal (trap above)
    done
    # the process exits on FINAL (or the supervisor's end); give it a moment, then stop it
    for _ in $(seq 1 50); do kill -0 "$EXT" 2>/dev/null || break; sleep 0.1; done
    if kill -0 "$EXT" 2>/dev/null; then
        say "$name still running: SIGINT"
        kill -INT "$EXT" 2>/dev/null
        for _ in $(seq 1 30); do kill -0 "$EXT" 2>/dev/null || break; sleep 0.1; done
        kill -KILL "$EXT" 2>/dev/null
    fi
    wait "$EXT"; ext_status=$?
    trap - INT TERM

    if [ -n "${EXT_LOG_FILTER:-}" ]; then
        grep "$EXT_LOG_FILTER" "$EXT_LOG" | tail -n "$lines" >&2
    else
        tail -n "$lines" "$EXT_LOG" >&2
    fi
    [ "$ext_status" = 0 ] || say "$name exited with status $ext_status"
    dir="$(sed -n 's/^wrote \(.*\) (telemetry\.csv.*$/\1/p' "$SUP_LOG" | tail -n 1)"
    if [ -n "$dir" ] && [ -d "$dir" ]; then
        mkdir -p "$dir/logs"
        cp "$SUP_LOG" "$dir/logs/supervisor-output.log"
        cp "$EXT_LOG" "$dir/logs/$log_name"
        rm -rf "$LOGDIR"
        grep -E '^(cycles|dropped samples|budget):' "$dir/logs/supervisor-output.log" >&2
        say "supervisor exited with status $status"
        echo "$dir"
    else
        say "supervisor exited with status $status and named no run folder; logs in $LOGDIR:"
        tail -n 20 "$SUP_LOG" >&2
        echo "$LOGDIR"
    fi
    exit "$status"
}
