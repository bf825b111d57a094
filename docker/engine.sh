#!/usr/bin/env bash
# A Docker engine for CI and for machines like the project's (no engine running, root, Debian):
#
#   docker/engine.sh start   # a daemon answers on $DOCKER_HOST (default /var/run/docker.sock);
#                            # if none does: install Debian's docker.io if missing, start dockerd
#                            # with a data root of its own, and remember its PID
#   docker/engine.sh stop    # stop the daemon that `start` started (by its PID), nothing else
#   docker/engine.sh status  # say which daemon answers and whether this script started it
#
# CFNET_DOCKER_DATA_ROOT (default /var/lib/cfnet-docker) keeps images and the build cache
# between runs, so a second CI run finds cached layers. The daemon's log goes to
# $CFNET_DOCKER_RUN/dockerd.log (default /run/cfnet-docker).
set -euo pipefail

DATA_ROOT="${CFNET_DOCKER_DATA_ROOT:-/var/lib/cfnet-docker}"
RUN_DIR="${CFNET_DOCKER_RUN:-/run/cfnet-docker}"
PIDFILE="$RUN_DIR/dockerd.pid"
STARTED="$RUN_DIR/started-by-cfnet"
LOG="$RUN_DIR/dockerd.log"
SOCKET="${DOCKER_HOST:-unix:///var/run/docker.sock}"
export DEBIAN_FRONTEND=noninteractive

say() { echo "engine: $*" >&2; }

# Debian's client (/usr/bin/docker, BuildKit built in) matches Debian's daemon; another client
# earlier on PATH may want plugins (buildx) that are not installed.
client() {
    if [ -x /usr/bin/docker ]; then echo /usr/bin/docker; else command -v docker; fi
}

answers() { "$(client)" -H "$SOCKET" version --format '{{.Server.Version}}' >/dev/null 2>&1; }

install_engine() {
    command -v dockerd >/dev/null && [ -x /usr/bin/docker ] && return 0
    [ "$(id -u)" -eq 0 ] || { say "need root to install docker.io"; exit 1; }
    say "apt-get install docker.io"
    # The package must not start its own daemon (through the init scripts) on the default root.
    local guard=""
    if [ ! -e /usr/sbin/policy-rc.d ]; then
        guard=/usr/sbin/policy-rc.d
        printf '#!/bin/sh\nexit 101\n' >"$guard" && chmod 0755 "$guard"
    fi
    apt-get update -q >/dev/null
    apt-get install -y -q --no-install-recommends docker.io >/dev/null || { [ -z "$guard" ] || rm -f "$guard"; exit 1; }
    [ -z "$guard" ] || rm -f "$guard"
}

start() {
    if answers; then
        say "a daemon already answers on $SOCKET ($("$(client)" -H "$SOCKET" version --format '{{.Server.Version}}')); using it"
        # Not started by this call: `stop` must leave it alone.
        rm -f "$STARTED"
        return 0
    fi
    install_engine
    mkdir -p "$RUN_DIR" "$DATA_ROOT"
    case "$SOCKET" in unix://*) ;; *) say "DOCKER_HOST=$SOCKET is not a unix socket; cannot start a daemon there"; exit 1 ;; esac
    say "starting dockerd (data root $DATA_ROOT, log $LOG)"
    setsid nohup dockerd --data-root "$DATA_ROOT" --exec-root "$RUN_DIR/exec" --pidfile "$PIDFILE" \
        -H "$SOCKET" >"$LOG" 2>&1 </dev/null &
    echo $! >"$STARTED"
    for _ in $(seq 1 120); do
        if answers; then
            say "dockerd $(cat "$STARTED") answers on $SOCKET"
            return 0
        fi
        kill -0 "$(cat "$STARTED")" 2>/dev/null || break
        sleep 0.5
    done
    say "dockerd did not come up; its log:"
    tail -n 30 "$LOG" >&2
    stop
    exit 1
}

stop() {
    [ -s "$STARTED" ] || { say "this script started no daemon; nothing to stop"; return 0; }
    local pid
    pid="$(cat "$STARTED")"
    # Only that PID, and only while it is still a dockerd (a stale file must not kill another process).
    if kill -0 "$pid" 2>/dev/null && [ "$(cat "/proc/$pid/comm" 2>/dev/null)" = dockerd ]; then
        say "stopping dockerd $pid"
        kill -TERM "$pid"
        for _ in $(seq 1 60); do kill -0 "$pid" 2>/dev/null || break; sleep 0.5; done
        kill -0 "$pid" 2>/dev/null && { say "dockerd $pid still runs after 30 s: SIGKILL"; kill -KILL "$pid"; }
    fi
    rm -f "$STARTED"
}

status() {
    if answers; then say "a daemon answers on $SOCKET"; else say "no daemon answers on $SOCKET"; fi
    if [ -s "$STARTED" ]; then say "started here: dockerd $(cat "$STARTED")"; fi
}

case "${1:-}" in
    start) start ;;
    stop) stop ;;
    status) status ;;
    client) client ;;
    *) sed -n '2,12p' "$0" >&2; exit 2 ;;
esac
