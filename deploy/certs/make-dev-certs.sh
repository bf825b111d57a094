#!/usr/bin/env bash
# Make a development PKI for the nginx edge: a fleet CA, a server certificate and robot
# (client) certificates, with openssl. Real deployments mount their own files instead.
#
#   deploy/certs/make-dev-certs.sh [-o DIR] [-n SERVER_NAME]... [-r ROBOT_NAME]... [-d DAYS]
#
#   -o DIR          output folder (default: deploy/certs/dev, which compose mounts)
#   -n SERVER_NAME  a DNS name or IP address robots use to reach nginx (repeatable; localhost
#                   and 127.0.0.1 are always included)
#   -r ROBOT_NAME   a robot to issue a client certificate for (repeatable; default: robot-001)
#   -d DAYS         validity of the server and robot certificates (default: 825)
#
# Writes DIR/ca.crt, ca.key, server.crt, server.key and ROBOT.crt, ROBOT.key for every robot.
# An existing CA in DIR is reused and an existing server certificate is kept unless -n is
# given, so more robots can be added later with -r alone. Keys are EC P-256,
# mode 0600 (the CA key never leaves this host: keep it offline in production).
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
out="$here/dev"
days=825
names=()
robots=()
while getopts "o:n:r:d:h" opt; do
    case "$opt" in
        o) out="$OPTARG" ;;
        n) names+=("$OPTARG") ;;
        r) robots+=("$OPTARG") ;;
        d) days="$OPTARG" ;;
        h) sed -n '2,18p' "$0"; exit 0 ;;
        *) sed -n '2,18p' "$0" >&2; exit 2 ;;
    esac
done
[ "${#robots[@]}" -gt 0 ] || robots=("robot-001")

command -v openssl >/dev/null || { echo "openssl is needed" >&2; exit 1; }
mkdir -p "$out"
umask 077
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

is_ip() { [[ "$1" =~ ^[0-9]+\.[0-9]+\.[0-9]+\.[0-9]+$ || "$1" == *:* ]]; }

# ---- the fleet CA
if [ ! -s "$out/ca.key" ] || [ ! -s "$out/ca.crt" ]; then
    openssl ecparam -name prime256v1 -genkey -noout -out "$out/ca.key"
    openssl req -x509 -new -key "$out/ca.key" -sha256 -days 3650 -subj "/O=CFNet fleet/CN=CFNet fleet development CA" \
        -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -addext "subjectKeyIdentifier=hash" \
        -out "$out/ca.crt"
    echo "made CA $out/ca.crt"
fi

sign() {  # sign NAME EXTFILE SUBJECT: NAME.key + NAME.crt signed by the CA
    local name="$1" ext="$2" subject="$3"
    openssl ecparam -name prime256v1 -genkey -noout -out "$out/$name.key"
    openssl req -new -key "$out/$name.key" -subj "$subject" -out "$tmp/$name.csr"
    openssl x509 -req -in "$tmp/$name.csr" -CA "$out/ca.crt" -CAkey "$out/ca.key" -CAcreateserial \
        -CAserial "$tmp/ca.srl" -days "$days" -sha256 -extfile "$ext" -out "$out/$name.crt" 2>/dev/null
    openssl verify -CAfile "$out/ca.crt" "$out/$name.crt" >/dev/null
}

# ---- the server certificate of nginx
san="DNS:localhost,IP:127.0.0.1,IP:::1"
for n in "${names[@]+"${names[@]}"}"; do
    if is_ip "$n"; then san="$san,IP:$n"; else san="$san,DNS:$n"; fi
done
cat >"$tmp/server.ext" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=serverAuth
subjectAltName=$san
EOF
if [ "${#names[@]}" -gt 0 ] || [ ! -s "$out/server.crt" ] || [ ! -s "$out/server.key" ]; then
    sign server "$tmp/server.ext" "/O=CFNet fleet/CN=${names[0]:-localhost}"
    echo "made server certificate $out/server.crt ($san)"
fi

# ---- robot (client) certificates
cat >"$tmp/client.ext" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth
EOF
for robot in "${robots[@]}"; do
    [[ "$robot" =~ ^[A-Za-z0-9._-]+$ ]] || { echo "bad robot name: $robot" >&2; exit 2; }
    sign "$robot" "$tmp/client.ext" "/O=CFNet fleet/OU=robots/CN=$robot"
    echo "made robot certificate $out/$robot.crt"
done
# Certificates are public; keys stay 0600 (nginx's master process reads them as root).
chmod 0644 "$out"/*.crt
