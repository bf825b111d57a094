// Validate rendered custom resources with the validators that @kubernetes-models generates from
// the upstream Go API types (prometheus-operator, KEDA): types, patterns, required fields.
// Unknown fields are not caught here; deploy/k8s/schemas (manifests.py validate) catches them.
//
//   python deploy/k8s/manifests.py validate --crs-json objects.json
//   node deploy/k8s/check_crds.mjs NODE_MODULES_DIR objects.json
//
// objects.json: a JSON list of ServiceMonitor, PrometheusRule and ScaledObject objects.
import { readFileSync } from "node:fs";
import { join } from "node:path";
import { pathToFileURL } from "node:url";

const [modules, file] = process.argv.slice(2);
if (!modules || !file) {
  console.error("usage: node check_crds.mjs NODE_MODULES_DIR objects.json");
  process.exit(2);
}
const models = {
  "monitoring.coreos.com/v1/ServiceMonitor": "@kubernetes-models/prometheus-operator/monitoring.coreos.com/v1/ServiceMonitor.js",
  "monitoring.coreos.com/v1/PrometheusRule": "@kubernetes-models/prometheus-operator/monitoring.coreos.com/v1/PrometheusRule.js",
  "keda.sh/v1alpha1/ScaledObject": "@kubernetes-models/keda/keda.sh/v1alpha1/ScaledObject.js",
};
let failed = 0;
for (const obj of JSON.parse(readFileSync(file, "utf8"))) {
  const key = `${obj.apiVersion}/${obj.kind}`;
  const name = `${obj.kind}/${obj.metadata?.name}`;
  if (!(key in models)) {
    console.error(`${name}: no upstream model for ${key}`);
    failed++;
    continue;
  }
  const module = await import(pathToFileURL(join(modules, models[key])).href);
  try {
    new module[obj.kind](obj).validate();
    console.log(`${name}: valid (${key}, upstream types)`);
  } catch (error) {
    console.error(`${name}: ${error.message}`);
    failed++;
  }
}
process.exit(failed ? 1 : 0);
