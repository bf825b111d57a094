#!/usr/bin/env bash
# The images' Debian base, built from a Debian mirror with debootstrap and imported into the
# local Docker engine: for sites (and CI machines) that reach a Debian mirror but no image registry.
#
#   deploy/airgap/base-image.sh [-m MIRROR] [-s SUITE] [-t TAG]
#
#   -m MIRROR  Debian mirror (default http://deb.debian.org/debian, or CFNET_DEBIAN_MIRROR);
#              it also becomes the image's apt source, so the Dockerfiles' apt-get uses it
#   -s SUITE   Debian release (default bookworm: python3 3.11)
#   -t TAG     image name (default cfnet-base:bookworm)
#
# The result is a minbase system like debian:bookworm-slim (apt, no docs, no man pages, no apt
# lists), with the security and updates suites of the same mirror host when it carries them.
# An image of that tag that exists already is kept (remove it to rebuild). Needs root,
# debootstrap and a running Docker engine.
set -euo pipefail

mirror="${CFNET_DEBIAN_MIRROR:-http://deb.debian.org/debian}"
suite=bookworm
tag=cfnet-base:bookworm
while getopts "m:s:t:h" opt; do
    case "$opt" in
        m) mirror="$OPTARG" ;;
        s) suite="$OPTARG" ;;
        t) tag="$OPTARG" ;;
        h) sed -n '2,15p' "$0"; exit 0 ;;
        *) sed -n '2,15p' "$0" >&2; exit 2 ;;
    esac
done
DOCKER="${DOCKER:-$( [ -x /usr/bin/docker ] && echo /usr/bin/docker || command -v docker )}"

if "$DOCKER" image inspect "$tag" >/dev/null 2>&1; then
    echo "base: $tag exists ($("$DOCKER" image inspect -f '{{.Created}}' "$tag")); keeping it"
    exit 0
fi
[ "$(id -u)" -eq 0 ] || { echo "base: debootstrap needs root" >&2; exit 1; }
if ! command -v debootstrap >/dev/null; then
    echo "base: apt-get install debootstrap"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends debootstrap >/dev/null
fi

root="$(mktemp -d /var/tmp/cfnet-base.XXXXXX)"
trap 'rm -rf "$root"' EXIT
echo "base: debootstrap --variant=minbase $suite from $mirror"
debootstrap --variant=minbase --include=ca-certificates "$suite" "$root" "$mirror" >"$root.log" 2>&1 \
    || { tail -n 30 "$root.log" >&2; rm -f "$root.log"; exit 1; }
rm -f "$root.log"

# apt sources: the same mirror; the security suite where the mirror host has one.
{
    echo "deb $mirror $suite main"
    echo "deb $mirror $suite-updates main"
    security="${mirror%/debian}/debian-security"
    if [ "$security" != "$mirror" ]; then echo "deb $security $suite-security main"; fi
} >"$root/etc/apt/sources.list"
# What debian:*-slim does: no docs or man pages in later installs, no apt caches, no recommends.
cat >"$root/etc/dpkg/dpkg.cfg.d/docker-slim" <<'CONF'
path-exclude /usr/share/doc/*
path-include /usr/share/doc/*/copyright
path-exclude /usr/share/man/*
path-exclude /usr/share/info/*
path-exclude /usr/share/locale/*
path-include /usr/share/locale/locale.alias
CONF
printf 'APT::Install-Recommends "false";\nAPT::Install-Suggests "false";\n' >"$root/etc/apt/apt.conf.d/docker-no-recommends"
printf 'Dir::Cache::pkgcache "";\nDir::Cache::srcpkgcache "";\n' >"$root/etc/apt/apt.conf.d/docker-no-cache"
printf '#!/bin/sh\nexit 101\n' >"$root/usr/sbin/policy-rc.d" && chmod 0755 "$root/usr/sbin/policy-rc.d"
rm -rf "$root"/var/lib/apt/lists/* "$root"/var/cache/apt/*.bin "$root"/var/cache/apt/archives/*.deb \
    "$root"/usr/share/doc/* "$root"/usr/share/man/* "$root"/usr/share/info/* "$root"/var/log/*.log \
    "$root"/tmp/* "$root"/var/tmp/*
mkdir -p "$root/tmp" && chmod 1777 "$root/tmp"

echo "base: docker import as $tag"
tar -C "$root" --numeric-owner -c . | "$DOCKER" import \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'CMD ["bash"]' \
    --message "debootstrap --variant=minbase $suite $mirror" - "$tag" >/dev/null
"$DOCKER" image ls "$tag" --format 'base: {{.Repository}}:{{.Tag}} {{.Size}}'
