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
# shellcheck source=../python/external_run.sh
. "$HERE/../python/external_run.sh"
start_supervisor "$(mktemp -d /tmp/mujoco-run.XXXXXX)" \
    run --scenario "$SCENARIO" --duration "$DURATION" --mode "$MODE" --external plant "${PASS[@]}"
EXT_LOG="$LOGDIR/plant.log"

# 4. the line that says how to connect
await_connect_line plant
say "connecting: mujoco_plant.py ${CONNECT[*]} ${PLANT_ARGS:-}(log: $EXT_LOG)"

# 5. the plant (exec'd by the interpreter itself: the process that creates the node is the one adopted)
read -r -a EXTRA <<<"${PLANT_ARGS:-}"
start_external "$VENV/bin/python" "$HERE/mujoco_plant.py" "${CONNECT[@]}" --supervisor-bin "$SUPERVISOR" "${EXTRA[@]}"

# 6. the end of the run
EXT_LOG_FILTER="^mujoco_plant.py: " finish_run mujoco_plant.py mujoco-plant.log 5
