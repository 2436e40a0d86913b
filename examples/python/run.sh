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
# shellcheck source=external_run.sh
. "$HERE/external_run.sh"
ARGS=(run)
[ "$HAVE_PRESET" = 1 ] || ARGS+=(--preset paper)
ARGS+=(--duration "$DURATION" --mode "$MODE" --external controller "${PASS[@]}")
start_supervisor "$(mktemp -d /tmp/pyctl-run.XXXXXX)" "${ARGS[@]}"
EXT_LOG="$LOGDIR/controller.log"

# 4. the line that says how to connect
await_connect_line controller
say "connecting: controller.py ${CONNECT[*]} ${CONTROLLER_ARGS:-}(log: $EXT_LOG)"

# 5. the controller
read -r -a EXTRA <<<"${CONTROLLER_ARGS:-}"
start_external "$VENV/bin/python" "$HERE/controller.py" "${CONNECT[@]}" "${EXTRA[@]}"

# 6. the end of the run
finish_run controller.py python-controller.log 3
