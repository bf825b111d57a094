#!/usr/bin/env bash
# Rolling upgrade of the `cfnet` replicas to another image, one replica at a time, without a
# failed request (docs/deploy.md §10; the stack test runs it under load):
#
#   COMPOSE_FILE=docker-compose.yml:docker-compose.cpu.yml:docker-compose.scale.yml \
#       deploy/rollout.sh cfnet-service:cpu-2026-12
#
# For each replica not on the new image:
#   1. start one more replica on the new image (compose up --no-recreate --scale N+1: the
#      running ones stay as they are),
#   2. wait until Docker calls it healthy (/readyz: a worker is warm),
#   3. wait until the edge routes to it (the edge adds a replica once its /readyz answers),
#   4. cordon one old replica at the edge (it gets no new request; the ones it has go on),
#      wait until the edge has reloaded without it and until nginx's workers from before the
#      reload have exited (they route by their old list; bounded by the edge's keepalive_time),
#   5. stop it with the drain grace (SIGTERM: accepted requests finish, streams end after their
#      received frames) and remove it, so that compose neither counts nor restarts it.
# Then every replica runs the new image. Put CFNET_IMAGE=<new image> into .env afterwards, or
# the next `docker compose up` goes back to the old one.
#
# Environment: COMPOSE (default `docker compose`), COMPOSE_FILE and COMPOSE_PROJECT_NAME (read by
# compose itself), STOP_TIMEOUT_S (140 = compose's stop_grace_period), HEALTHY_TIMEOUT_S (600),
# OLD_WORKERS_TIMEOUT_S (90).
set -euo pipefail

new="${1:-}"
[ -n "$new" ] || { sed -n '2,23p' "$0" >&2; exit 2; }
read -r -a compose <<<"${COMPOSE:-docker compose}"
DOCKER="${DOCKER:-$( [ -x /usr/bin/docker ] && echo /usr/bin/docker || command -v docker )}"
stop_timeout="${STOP_TIMEOUT_S:-140}"
healthy_timeout="${HEALTHY_TIMEOUT_S:-600}"
old_workers_timeout="${OLD_WORKERS_TIMEOUT_S:-90}"

say() { echo "rollout: $*" >&2; }
replicas() { "${compose[@]}" ps -q cfnet; }
image_of() { "$DOCKER" inspect -f '{{.Config.Image}}' "$1"; }
address_of() { "$DOCKER" inspect -f '{{range .NetworkSettings.Networks}}{{.IPAddress}} {{end}}' "$1"; }
"$DOCKER" image inspect "$new" >/dev/null || { say "no image $new (build it first)"; exit 1; }

edge="$("${compose[@]}" ps -q nginx)"
[ -n "$edge" ] || { say "the edge (nginx) is not running"; exit 1; }

wait_healthy() {
    local id="$1" deadline=$((SECONDS + healthy_timeout)) status
    while :; do
        status="$("$DOCKER" inspect -f '{{.State.Health.Status}}' "$id")"
        [ "$status" = healthy ] && return 0
        [ "$("$DOCKER" inspect -f '{{.State.Running}}' "$id")" = true ] || { say "$id stopped while starting"; return 1; }
        [ $SECONDS -lt $deadline ] || { say "$id not healthy after ${healthy_timeout} s ($status)"; return 1; }
        sleep 1
    done
}

wait_routed() {
    local id="$1" deadline=$((SECONDS + 60)) ip
    for ip in $(address_of "$id"); do
        while ! "$DOCKER" exec "$edge" grep -q "server $ip:" /etc/nginx/nginx.conf; do
            [ $SECONDS -lt $deadline ] || { say "the edge does not route to $ip after 60 s"; return 1; }
            sleep 0.5
        done
    done
}

# nginx workers from before the reloads: they still route by the list they started with.
old_workers() {
    "$DOCKER" exec "$edge" sh -c 'for f in /proc/[0-9]*/cmdline; do tr "\0" " " <"$f"; echo; done 2>/dev/null' |
        grep -c "worker process is shutting down" || true
}

wait_old_workers() {
    local deadline=$((SECONDS + old_workers_timeout)) n
    while n="$(old_workers)" && [ "$n" -gt 0 ]; do
        [ $SECONDS -lt $deadline ] || { say "$n old nginx worker(s) still open after ${old_workers_timeout} s (long streams): stopping anyway, the drain ends them"; return 0; }
        sleep 1
    done
}

wait_unrouted() {
    local deadline=$((SECONDS + 30)) ip
    for ip in $1; do
        while "$DOCKER" exec "$edge" grep -q "server $ip:" /etc/nginx/nginx.conf; do
            [ $SECONDS -lt $deadline ] || { say "the edge still routes to $ip after 30 s"; return 1; }
            sleep 0.5
        done
    done
}

mapfile -t all < <(replicas)
[ "${#all[@]}" -gt 0 ] || { say "no running cfnet replica"; exit 1; }
old=()
for id in "${all[@]}"; do [ "$(image_of "$id")" = "$new" ] || old+=("$id"); done
say "${#all[@]} replica(s), ${#old[@]} to move to $new"

for id in "${old[@]}"; do
    count="$(replicas | wc -l)"
    before="$(replicas | sort)"
    CFNET_IMAGE="$new" "${compose[@]}" up -d --no-deps --no-recreate --no-build --scale "cfnet=$((count + 1))" cfnet >&2
    added="$(comm -13 <(echo "$before") <(replicas | sort))"
    [ "$(echo "$added" | grep -c .)" -eq 1 ] || { say "expected one new replica, got: ${added:-none}"; exit 1; }
    say "started $("$DOCKER" inspect -f '{{.Name}}' "$added") on $new; waiting for it to be healthy"
    wait_healthy "$added"
    wait_routed "$added"
    say "$("$DOCKER" inspect -f '{{.Name}}' "$added") takes traffic; draining $("$DOCKER" inspect -f '{{.Name}}' "$id")"
    ips="$(address_of "$id")"
    for ip in $ips; do
        "$DOCKER" exec "$edge" sh -c "echo $ip >>\"\${EDGE_CORDON:-/run/cfnet-edge/cordon}\""
    done
    wait_unrouted "$ips"
    # An old worker keeps the connections it had (each takes new calls for up to the edge's
    # keepalive_time, 30 s) and routes them by its old list, which has this replica.
    wait_old_workers
    "$DOCKER" stop -t "$stop_timeout" "$id" >/dev/null
    "$DOCKER" rm "$id" >/dev/null
    # the address is free again: a later replica may get it
    for ip in $ips; do
        "$DOCKER" exec "$edge" sh -c "f=\"\${EDGE_CORDON:-/run/cfnet-edge/cordon}\"; grep -vxF $ip \"\$f\" >\"\$f.new\" || true; mv \"\$f.new\" \"\$f\""
    done
done

for id in $(replicas); do
    [ "$(image_of "$id")" = "$new" ] || { say "$id still runs $(image_of "$id")"; exit 1; }
done
say "done: $(replicas | wc -l) replica(s) on $new (set CFNET_IMAGE=$new in .env)"
