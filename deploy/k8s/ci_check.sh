#!/usr/bin/env bash
# Kubernetes checks of CI (deploy/ci_checks.sh calls this; docs/k8s.md, "What is tested"):
#   1. base/prometheusrule.yaml is what deploy/prometheus/rules/*.yml generate;
#   2. every overlay renders with `kubectl kustomize` and validates offline and strictly:
#      built-in kinds with kubernetes-validate for Kubernetes 1.29 and the newest it knows, the
#      custom resources with the vendored schemas of deploy/k8s/schemas;
#   3. the custom resources again, with the validators @kubernetes-models generates from the
#      upstream Go types (npm: tools/package.json pins them and buf; `npm ci --prefix tools`).
# Offline once the dev lock (kubernetes-validate is in the deploy extra) and tools/ are installed.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY="${PY:-.venv/bin/python}"

step() { echo "== deploy: k8s: $*"; }

command -v kubectl >/dev/null || {
    echo "kubectl (with its built-in kustomize) is needed to render deploy/k8s" >&2
    exit 1
}
"$PY" -c "import kubernetes_validate" 2>/dev/null || {
    echo "kubernetes-validate is missing from $PY's environment: make install (requirements/dev.lock)" >&2
    exit 1
}
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

step "base/prometheusrule.yaml matches deploy/prometheus/rules"
"$PY" deploy/k8s/manifests.py gen-rules --check

step "kubectl kustomize + kubernetes-validate (strict) + vendored CRD schemas, every overlay ($(kubectl version --client 2>/dev/null | tr '\n' ' '))"
"$PY" deploy/k8s/manifests.py validate --crs-json "$tmp/crs.json"

modules=tools/node_modules
if [ ! -f "$modules/@kubernetes-models/prometheus-operator/package.json" ] \
    || [ ! -f "$modules/@kubernetes-models/keda/package.json" ]; then
    step "npm ci --prefix tools (tools/package-lock.json)"
    npm ci --prefix tools --silent --no-audit --no-fund
fi
step "custom resources against the upstream-generated validators"
node deploy/k8s/check_crds.mjs "$modules" "$tmp/crs.json"
