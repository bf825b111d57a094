#!/usr/bin/env bash
# The versions of the machine's own tools that CI's tests drive (deploy/ci_checks.sh prints them
# first, so every CI log records what it ran with; docs/deploy.md, "The machine's tools", keeps
# the versions the suite was last run with). Python and npm packages are not here: their
# versions come from requirements/dev.lock and tools/package-lock.json. The tests check what they
# need of these tools (nginx modules, `nginx -t`, promtool's subcommands), not their versions.
set -uo pipefail

deb() { dpkg-query -W -f='${Version}' "$1" 2>/dev/null || echo "not installed"; }
first() { "$@" 2>&1 | head -n 1; }

printf '%-12s %-28s %s\n' tool "Debian package" "what it says"
printf '%-12s %-28s %s\n' nginx "nginx $(deb nginx)" "$(first nginx -v)"
printf '%-12s %-28s %s\n' prometheus "prometheus $(deb prometheus)" "$(first prometheus --version)"
printf '%-12s %-28s %s\n' promtool "prometheus $(deb prometheus)" "$(first promtool --version)"
printf '%-12s %-28s %s\n' docker "docker.io $(deb docker.io)" "$(first docker --version)"
printf '%-12s %-28s %s\n' debootstrap "debootstrap $(deb debootstrap)" "-"
printf '%-12s %-28s %s\n' openssl "openssl $(deb openssl)" "$(first openssl version)"
for wallpapers in lomiri-wallpapers-16.04 mate-backgrounds plasma-workspace-wallpapers opencv-doc; do
    printf '%-12s %-28s %s\n' textures "$wallpapers $(deb "$wallpapers")" "-"
done
printf '%-12s %-28s %s\n' kubectl "-" "$(kubectl version --client 2>/dev/null | head -n 1)"
printf '%-12s %-28s %s\n' node "-" "$(first node --version)"
printf '%-12s %-28s %s\n' npm "-" "$(first npm --version)"
printf '%-12s %-28s %s\n' python3 "-" "$(first python3 --version)"
printf '%-12s %-28s %s\n' cpu "-" "$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | sed 's/^ //'), $(nproc) cores"
exit 0
