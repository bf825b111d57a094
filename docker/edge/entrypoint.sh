#!/bin/sh
# Entry point of the edge image (docker/edge/Dockerfile): nginx in front of the replicas that are
# ready, and only those.
#
# 1. Renders /etc/nginx/templates/*.template into $NGINX_ENVSUBST_OUTPUT_DIR (default
#    /etc/nginx/conf.d) with envsubst, substituting only the variables whose names match
#    $NGINX_ENVSUBST_FILTER: what the official nginx image does.
# 2. In the rendered nginx.conf, an upstream `server NAME:PORT ...;` line whose NAME is a host
#    name (compose: `cfnet`) stands for every replica behind that name: the line is written once
#    per replica address that Docker's DNS answers and whose GET /readyz (EDGE_READY_PORT,
#    default 8080) answers 200. No ready replica: every address (they answer 503 themselves); no
#    address at all: one `down` server, so nginx answers 502, which the template turns into its
#    JSON 503 / gRPC UNAVAILABLE. (The same expansion deploy/render.py does for fixed addresses.)
# 3. Every EDGE_WATCH_INTERVAL_S seconds (default 1) it does that again and, when the set
#    changed, checks the new configuration and reloads nginx. A reload is graceful: requests in
#    flight finish on the old workers. So a draining replica (SIGTERM: /readyz turns 503) leaves
#    within a second, before it exits; a new or restarted one joins once it is warm.
#    An address listed in $EDGE_CORDON (default /run/cfnet-edge/cordon, one a line) is left out
#    even while ready: deploy/rollout.sh cordons a replica there before it stops it, so the edge
#    sends it nothing new by the time it drains.
# 4. Runs the command (nginx in the foreground).
set -eu

log() { echo "{\"time\":\"$(date -u +%Y-%m-%dT%H:%M:%SZ)\",\"logger\":\"cfnet-edge\",\"message\":\"$*\"}" >&2; }

templates=/etc/nginx/templates
out="${NGINX_ENVSUBST_OUTPUT_DIR:-/etc/nginx/conf.d}"
filter="${NGINX_ENVSUBST_FILTER:-}"
if [ -d "$templates" ]; then
    # shellcheck disable=SC2016 # the ${NAME} list is for envsubst, not the shell
    defined="$(printf '${%s} ' $(awk "END { for (name in ENVIRON) { print ( name ~ /${filter}/ ) ? name : \"\" } }" </dev/null))"
    for template in "$templates"/*.template; do
        [ -f "$template" ] || continue
        target="$out/$(basename "$template" .template)"
        envsubst "$defined" <"$template" >"$target"
        log "rendered $template to $target"
    done
fi

conf=/etc/nginx/nginx.conf
named="$conf.names"
ready_port="${EDGE_READY_PORT:-8080}"
cordon="${EDGE_CORDON:-/run/cfnet-edge/cordon}"
mkdir -p "$(dirname "$cordon")" && touch "$cordon"
# Upstream server lines by host name (IPs need no watching): the names to resolve.
names_in() {
    awk '/^[ \t]*upstream[ \t]/ { up = 1 } up && /^[ \t]*}/ { up = 0 }
         up && $1 == "server" { split($2, a, ":"); if (a[1] ~ /[a-zA-Z]/) print a[1] }' "$1" | sort -u
}

# The addresses behind the names, ready ones first: prints "READY|RESOLVED".
replicas() {
    resolved=""
    ready=""
    for name in $hosts; do
        for ip in $(getent ahostsv4 "$name" 2>/dev/null | awk '{print $1}' | sort -u); do
            grep -qxF "$ip" "$cordon" 2>/dev/null && continue
            resolved="$resolved $ip"
            if wget -q -T 1 -t 1 -O /dev/null "http://$ip:$ready_port/readyz" 2>/dev/null; then
                ready="$ready $ip"
            fi
        done
    done
    echo "${ready# }|${resolved# }"
}

# Write nginx.conf from the named one: each `server NAME:PORT ...;` line once per address.
expand() {
    addresses="$1"
    awk -v names="$hosts" -v addrs="$addresses" '
        BEGIN { n = split(names, nm, " "); for (i = 1; i <= n; i++) watched[nm[i]] = 1; k = split(addrs, ad, " ") }
        /^[ \t]*upstream[ \t]/ { up = 1 }
        up && /^[ \t]*}/ { up = 0 }
        up && $1 == "server" {
            split($2, hp, ":")
            if (hp[1] in watched) {
                indent = $0; sub(/[^ \t].*$/, "", indent)
                if (k == 0) { print indent "server 127.0.0.1:9 down;  # no replica resolves"; next }
                for (i = 1; i <= k; i++) { line = $0; sub(hp[1] ":", ad[i] ":", line); print line }
                next
            }
        }
        { print }' "$named" >"$conf.new"
    mv "$conf.new" "$conf"
}

pick() {  # READY|RESOLVED -> the addresses to route to
    r="${1%%|*}"
    if [ -n "$r" ]; then echo "$r"; else echo "${1#*|}"; fi
}

if [ "${1:-}" = nginx ] && [ -f "$conf" ]; then
    [ -f "$named" ] || cp "$conf" "$named"
    hosts="$(names_in "$named" | tr '\n' ' ')"
    if [ -n "${hosts# }" ]; then
        state="$(replicas)"
        current="$(pick "$state")"
        expand "$current"
        log "upstreams ${hosts% }: routing to [${current}] (ready [${state%%|*}])"
        (
            while sleep "${EDGE_WATCH_INTERVAL_S:-1}"; do
                state="$(replicas)"
                want="$(pick "$state")"
                [ "$want" != "$current" ] || continue
                expand "$want"
                if nginx -t -q 2>/dev/null && nginx -s reload 2>/dev/null; then
                    log "replicas changed from [${current}] to [${want}] (ready [${state%%|*}]): nginx reloaded"
                    current="$want"
                else
                    log "the configuration for [${want}] did not load; keeping [${current}]"
                    expand "$current"
                fi
            done
        ) &
    fi
fi
exec "$@"
