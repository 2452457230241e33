# shellcheck shell=bash
# Helpers sourced (by bash) before every HIL script body, in user-mode Linux and on the host alike.
#
# Environment provided by tests/hil/uml.py:
#   PY           the Python interpreter running pytest (the project's venv), absolute path
#   REPO         repository root (also first on PYTHONPATH)
#   WORK         per-run scratch directory on the host filesystem (the script's cwd); files passed
#                with run(files=...) are here
#   OUT          output directory; every file in it comes back in HilResult.outputs
#   CAN_CHANNEL  the SocketCAN interface to use (vcan0)
#   HIL_BACKEND  "uml" or "host"
#
# Processes:
#   hil_bg NAME CMD [ARGS...]   start CMD in the background; stdout/stderr go to $OUT/NAME.out and
#                               $OUT/NAME.err, its pid to $OUT/NAME.pid
#   hil_pid NAME                print the pid of NAME
#   hil_kill NAME [SIGNAL]      send SIGNAL (default KILL) to NAME
#   hil_wait NAME               wait for NAME; sets HIL_RC to its exit status (128+N if killed by
#                               signal N) and writes it to $OUT/NAME.rc; always returns 0
#   hil_sleep SECS              sleep without forking (a fork+exec costs ~0.1 s under UML)
#   hil_wait_line FILE TEXT SECS  wait until a line of FILE contains TEXT; returns 1 on timeout
#   hil_wait_file PATH [SECS]   wait until PATH exists (whole seconds, default 30); returns 1
#                               on timeout
# Whatever is still running when the script ends is killed.

declare -A HIL_PIDS=()
HIL_RC=

hil_bg() {
    local name=$1
    shift
    "$@" >"$OUT/$name.out" 2>"$OUT/$name.err" </dev/null &
    HIL_PIDS[$name]=$!
    echo "$!" >"$OUT/$name.pid"
}

hil_pid() {
    echo "${HIL_PIDS[$1]}"
}

hil_kill() {
    kill "-${2:-KILL}" "${HIL_PIDS[$1]}"
}

hil_wait() {
    local rc=0
    wait "${HIL_PIDS[$1]}" || rc=$?
    HIL_RC=$rc
    echo "$rc" >"$OUT/$1.rc"
    return 0
}

hil_sleep() {
    # read -t on a pipe that never gets data: a sleep built into bash (needs /dev/fd).
    if [ -z "${HIL_SLEEP_FD:-}" ]; then
        exec {HIL_SLEEP_FD}<> <(:) || HIL_SLEEP_FD=none
    fi
    if [ "$HIL_SLEEP_FD" = none ]; then
        sleep "$1"
    else
        read -r -t "$1" -u "$HIL_SLEEP_FD" _ || true
    fi
}

hil_wait_line() {  # FILE TEXT SECS: until a line of FILE contains TEXT (shell builtins only)
    local i=0 line
    while [ "$i" -lt $(($3 * 20)) ]; do
        if [ -e "$1" ]; then
            while IFS= read -r line; do [[ $line == *"$2"* ]] && return 0; done < "$1"
        fi
        hil_sleep 0.05
        i=$((i + 1))
    done
    echo "hil_wait_line: no '$2' in $1 after $3 s" >&2
    return 1
}

hil_wait_file() {
    local path=$1 secs=${2:-30} i=0
    while [ ! -e "$path" ]; do
        if [ "$i" -ge $((secs * 20)) ]; then
            echo "hil_wait_file: timed out after ${secs}s waiting for $path" >&2
            return 1
        fi
        hil_sleep 0.05
        i=$((i + 1))
    done
}
