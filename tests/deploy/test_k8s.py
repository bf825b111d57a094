"""The Kubernetes manifests of deploy/k8s against the code they deploy.

Every test reads what ``kubectl kustomize`` renders (skipped where kubectl is missing; CI's
deploy/ci_checks.sh requires it) and checks it against the service itself: probe paths and
ports against the app's routes and ``Settings``, the autoscalers' metrics against a live
``/metrics``, the grace period against the timeout and drain settings, env names against
``Settings`` fields, the PrometheusRule against deploy/prometheus/rules, the ingress against
deploy/nginx, and readiness going false on SIGTERM in a real server.
"""

from __future__ import annotations

import importlib.util
import math
import re
import shutil
import signal
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import httpx
import pytest
import yaml

from service.settings import Settings
from tests.deploy.support import DEPLOY, REPO
from tests.service.helpers import ServiceProcess, pair_files, parse_metrics, random_pair


def _load_manifests() -> ModuleType:
    name = "cfnet_deploy_k8s_manifests"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, DEPLOY / "k8s" / "manifests.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


manifests = _load_manifests()
OVERLAYS = ["gpu", "cpu", "keda"]
needs_kubectl = pytest.mark.system(
    shutil.which("kubectl") is not None, reason="kubectl (with kustomize) is not installed"
)
pytestmark = needs_kubectl

_RENDERED: dict[str, list[dict[str, Any]]] = {}


def rendered(overlay: str) -> list[dict[str, Any]]:
    if overlay not in _RENDERED:
        _RENDERED[overlay] = manifests.render(overlay)
    return _RENDERED[overlay]


def one(objects: list[dict[str, Any]], kind: str, name: str | None = None) -> dict[str, Any]:
    found = [o for o in objects if o["kind"] == kind and (name is None or o["metadata"]["name"] == name)]
    assert len(found) == 1, f"expected one {kind} {name or ''}, found {len(found)}"
    return found[0]


def container(objects: list[dict[str, Any]]) -> dict[str, Any]:
    pod = one(objects, "Deployment", "cfnet")["spec"]["template"]["spec"]
    assert [c["name"] for c in pod["containers"]] == ["cfnet"]
    return dict(pod["containers"][0])


def env_of(c: dict[str, Any]) -> dict[str, dict[str, Any]]:
    names = [e["name"] for e in c["env"]]
    assert len(names) == len(set(names)), f"duplicate env names: {names}"
    return {e["name"]: e for e in c["env"]}


def cpu_quantity(value: str) -> float:
    return float(value[:-1]) / 1000 if str(value).endswith("m") else float(value)


def settings_of(c: dict[str, Any], monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Settings:
    """The Settings the pod's process would build from its environment (the checkpoint swapped
    for a local file, the downward-API thread count resolved as the kubelet resolves it)."""
    for key in list(__import__("os").environ):
        if key.startswith("CFNET_"):
            monkeypatch.delenv(key)
    fake_weights = tmp_path / "cfnet.ckpt"
    fake_weights.write_bytes(b"not read")
    for name, entry in env_of(c).items():
        if "value" in entry:
            value = str(entry["value"])
        else:
            ref = entry["valueFrom"]["resourceFieldRef"]
            section, resource = ref["resource"].split(".")
            quantity = cpu_quantity(c["resources"][section][resource])
            value = str(math.ceil(quantity / cpu_quantity(ref.get("divisor", "1"))))
        monkeypatch.setenv(name, str(fake_weights) if name == "CFNET_CHECKPOINT" else value)
    return Settings()


def prestop_sleep_s(c: dict[str, Any]) -> float:
    command = c["lifecycle"]["preStop"]["exec"]["command"]
    found = re.fullmatch(r"import time; time\.sleep\((\d+(?:\.\d+)?)\)", command[-1])
    assert command[:2] == ["python", "-c"] and found, f"unexpected preStop {command}"
    return float(found.group(1))


# ----------------------------------------------------------------------------- validation


@pytest.mark.parametrize("overlay", [*OVERLAYS, *manifests.VARIANTS])
def test_every_overlay_renders_and_validates_strictly(overlay: str) -> None:
    pytest.importorskip("kubernetes_validate")
    versions = manifests.kubernetes_versions()
    assert versions[0] == "1.29" and len(versions) == 2, versions
    if overlay in manifests.VARIANTS:
        base, components = manifests.VARIANTS[overlay]
        objects = manifests.render_variant(base, components)
    else:
        objects = rendered(overlay)
    errors = [message for obj in objects for message in manifests.object_errors(obj, versions)]
    assert not errors, "\n".join(errors)
    assert {"Deployment", "Service", "PodDisruptionBudget", "NetworkPolicy", "ServiceMonitor", "PrometheusRule"} <= {
        o["kind"] for o in objects
    }


def test_the_validators_reject_what_the_api_server_would() -> None:
    """The checks are not vacuous: an unknown field, a wrong type, a bad duration are errors."""
    pytest.importorskip("kubernetes_validate")
    versions = manifests.kubernetes_versions()
    objects = rendered("keda")

    def errors(obj: dict[str, Any]) -> list[str]:
        return list(manifests.object_errors(obj, versions))

    deployment = yaml.safe_load(yaml.safe_dump(one(objects, "Deployment")))
    deployment["spec"]["template"]["spec"]["containers"][0]["imagePullPolcy"] = "Always"
    assert any("imagePullPolcy" in e for e in errors(deployment))
    deployment = yaml.safe_load(yaml.safe_dump(one(objects, "Deployment")))
    deployment["spec"]["template"]["spec"]["terminationGracePeriodSeconds"] = "165"
    assert errors(deployment)
    monitor = yaml.safe_load(yaml.safe_dump(one(objects, "ServiceMonitor")))
    monitor["spec"]["endpoints"][0]["intervall"] = "5s"
    assert any("intervall" in e for e in errors(monitor))
    monitor["spec"]["endpoints"][0] = {"port": "http", "interval": "5 seconds"}
    assert any("interval" in e for e in errors(monitor))
    rule = yaml.safe_load(yaml.safe_dump(one(objects, "PrometheusRule")))
    rule["spec"]["groups"][1]["rules"][0]["record"] = "both:record_and_alert"
    assert errors(rule)
    scaled = yaml.safe_load(yaml.safe_dump(one(objects, "ScaledObject")))
    scaled["spec"]["minReplicaCount"] = "2"
    assert any("minReplicaCount" in e for e in errors(scaled))
    scaled = yaml.safe_load(yaml.safe_dump(one(objects, "ScaledObject")))
    scaled["spec"]["advanced"]["horizontalPodAutoscalerConfig"]["behavior"]["scaleDown"]["stabilisation"] = 1
    assert any("stabilisation" in e for e in errors(scaled))
    unknown = {"apiVersion": "example.com/v1", "kind": "Widget", "metadata": {"name": "w"}, "spec": {}}
    assert any("no vendored schema" in e for e in errors(unknown))


# ----------------------------------------------------------------------------- probes, env, grace


def _app_routes() -> dict[str, set[str]]:
    from service.http import create_app
    from service.metrics import Metrics
    from tests.service.fakes import FakeEngine

    app = create_app(FakeEngine(), Metrics(), Settings(allow_random_weights=True))  # type: ignore[arg-type]
    # the app's own routes (docs, openapi.json) and the API's, as its OpenAPI document lists them
    # (they sit on an included APIRouter)
    routes = {str(getattr(r, "path", "")): set(getattr(r, "methods", set()) or set()) for r in app.routes}
    routes.update({path: {method.upper() for method in ops} for path, ops in app.openapi()["paths"].items()})
    return routes


@pytest.mark.parametrize("overlay", OVERLAYS)
def test_probes_use_the_apps_routes_and_the_configured_port(
    overlay: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    c = container(rendered(overlay))
    settings = settings_of(c, monkeypatch, tmp_path)
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    assert ports == {"http": settings.http_port, "grpc": settings.grpc_port}
    assert (settings.http_port, settings.grpc_port) == (Settings.model_fields["http_port"].default, 50051)
    assert settings.host == "0.0.0.0", "the pod must listen on its pod IP, not loopback"
    routes = _app_routes()
    probes = {kind: c[kind]["httpGet"] for kind in ("startupProbe", "readinessProbe", "livenessProbe")}
    for kind, probe in probes.items():
        assert probe["path"] in routes and "GET" in routes[probe["path"]], f"{kind} {probe['path']} is no GET route"
        assert ports[probe["port"]] == settings.http_port, f"{kind} probes port {probe['port']}"
    assert probes["readinessProbe"]["path"] == "/readyz", "readiness must follow the engine (warm, not draining)"
    assert probes["livenessProbe"]["path"] == "/healthz", "liveness must not fail while a worker warms up"
    startup = c["startupProbe"]
    assert startup["periodSeconds"] * startup["failureThreshold"] >= 120


def test_readiness_probe_answers_follow_the_engine() -> None:
    """The probe paths mean what the manifests assume: /readyz 503 while draining or loading,
    /healthz 200 regardless (so liveness never kills a pod that drains or warms up)."""
    from fastapi.testclient import TestClient

    from service.http import create_app
    from service.metrics import Metrics
    from tests.service.fakes import FakeEngine

    c = container(rendered("gpu"))
    ready_path, live_path = c["readinessProbe"]["httpGet"]["path"], c["livenessProbe"]["httpGet"]["path"]
    engine = FakeEngine()
    with TestClient(create_app(engine, Metrics(), Settings(allow_random_weights=True))) as client:  # type: ignore[arg-type]
        assert client.get(ready_path).status_code == 200
        engine.ready, engine.draining = False, True
        answer = client.get(ready_path)
        assert answer.status_code == 503 and answer.json() == {"error": "not_ready", "detail": "draining"}
        assert client.get(live_path).status_code == 200
        engine.draining = False
        assert client.get(ready_path).status_code == 503
        assert client.get(live_path).status_code == 200


@pytest.mark.parametrize("overlay", OVERLAYS)
def test_env_names_are_settings_fields_and_parse(overlay: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    c = container(rendered(overlay))
    fields = {f"CFNET_{name.upper()}" for name in Settings.model_fields}
    names = set(env_of(c))
    assert names <= fields, f"not Settings fields: {sorted(names - fields)}"
    pod = one(rendered(overlay), "Deployment")["spec"]["template"]["spec"]
    # Service links would add CFNET_PORT, CFNET_SERVICE_HOST, ... for the Service named cfnet.
    assert pod["enableServiceLinks"] is False
    settings = settings_of(c, monkeypatch, tmp_path)  # raises on a value Settings refuses
    assert settings.log_format == "json"


@pytest.mark.parametrize("overlay", OVERLAYS)
def test_grace_period_covers_prestop_and_the_longest_accepted_request(
    overlay: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    deployment = one(rendered(overlay), "Deployment")
    c = container(rendered(overlay))
    settings = settings_of(c, monkeypatch, tmp_path)
    grace = deployment["spec"]["template"]["spec"]["terminationGracePeriodSeconds"]
    sleep = prestop_sleep_s(c)
    # A request accepted in the last moment before SIGTERM may run max_timeout_s; SIGTERM waits
    # shutdown_grace_s for accepted requests; then the workers stop.
    assert settings.shutdown_grace_s >= settings.max_timeout_s
    longest = max(settings.shutdown_grace_s, settings.max_timeout_s)
    assert grace >= sleep + settings.shutdown_delay_s + longest + 10, (grace, sleep, settings)
    # The endpoints must be gone before SIGTERM: a few readiness periods of sleep.
    assert sleep >= 2 * c["readinessProbe"]["periodSeconds"]
    # A rollout waits for a new pod to warm up before it calls the rollout stuck.
    assert deployment["spec"]["progressDeadlineSeconds"] > settings.worker_start_timeout_s


def test_prestop_runs_with_the_images_own_interpreter() -> None:
    """The hook needs no binary beyond the one the image runs (its ENTRYPOINT)."""
    dockerfile = (REPO / "docker" / "Dockerfile").read_text()
    entrypoints = re.findall(r"^ENTRYPOINT\s+(\[.*\])\s*$", dockerfile, flags=re.M)
    assert entrypoints, "docker/Dockerfile has no exec-form ENTRYPOINT"
    entry = yaml.safe_load(entrypoints[-1])
    for overlay in OVERLAYS:
        c = container(rendered(overlay))
        assert c["lifecycle"]["preStop"]["exec"]["command"][0] == entry[0]
        assert c["image"].startswith("cfnet-service:")


@pytest.mark.parametrize("overlay", OVERLAYS)
def test_pod_security_matches_the_image(overlay: str) -> None:
    objects = rendered(overlay)
    pod = one(objects, "Deployment")["spec"]["template"]["spec"]
    c = container(objects)
    dockerfile = (REPO / "docker" / "Dockerfile").read_text()
    uid = re.search(r"useradd[^\n]*--uid (\d+)", dockerfile)
    assert uid and int(uid.group(1)) == 10001
    for ctx in (pod["securityContext"], c["securityContext"]):
        assert ctx["runAsNonRoot"] is True and ctx["runAsUser"] == 10001 and ctx["runAsGroup"] == 10001
        assert ctx["seccompProfile"] == {"type": "RuntimeDefault"}
    assert c["securityContext"]["readOnlyRootFilesystem"] is True
    assert c["securityContext"]["allowPrivilegeEscalation"] is False
    assert c["securityContext"]["capabilities"] == {"drop": ["ALL"]}
    volumes = {v["name"]: v for v in pod["volumes"]}
    mounts = {m["mountPath"]: m for m in c["volumeMounts"]}
    assert "emptyDir" in volumes[mounts["/tmp"]["name"]]
    assert volumes[mounts["/dev/shm"]["name"]]["emptyDir"]["medium"] == "Memory"
    checkpoint = env_of(c)["CFNET_CHECKPOINT"]["value"]
    weights = [m for path, m in mounts.items() if checkpoint.startswith(path.rstrip("/") + "/")]
    assert len(weights) == 1 and weights[0]["readOnly"] is True
    claim = volumes[weights[0]["name"]]["persistentVolumeClaim"]
    assert claim["readOnly"] is True
    pvc = one(objects, "PersistentVolumeClaim", claim["claimName"])
    assert pvc["spec"]["accessModes"] == ["ReadOnlyMany"]
    namespace = one(objects, "Namespace")
    assert namespace["metadata"]["labels"]["pod-security.kubernetes.io/enforce"] == "restricted"
    assert one(objects, "ServiceAccount")["automountServiceAccountToken"] is False


# ----------------------------------------------------------------------------- devices, threads


@pytest.mark.parametrize("overlay", ["gpu", "keda"])
def test_gpu_pods_get_one_gpu_and_one_worker_on_it(
    overlay: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    objects = rendered(overlay)
    c = container(objects)
    pod = one(objects, "Deployment")["spec"]["template"]["spec"]
    assert c["resources"]["limits"]["nvidia.com/gpu"] == "1" == c["resources"]["requests"]["nvidia.com/gpu"]
    monkeypatch.setenv("CFNET_PRECISION", "fp32")
    settings = settings_of(c, monkeypatch, tmp_path)
    assert settings.devices == ["cuda:0"], "the device plugin shows the pod its one GPU as cuda:0"
    assert c["image"] == "cfnet-service:gpu"
    assert pod["nodeSelector"] and any(t["key"] == "nvidia.com/gpu" for t in pod["tolerations"])


@pytest.mark.parametrize("overlay", OVERLAYS)
def test_worker_threads_equal_the_cpu_limit(overlay: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    c = container(rendered(overlay))
    ref = env_of(c)["CFNET_WORKER_THREADS"]["valueFrom"]["resourceFieldRef"]
    assert ref == {"containerName": "cfnet", "resource": "limits.cpu", "divisor": "1"}
    limits, requests = c["resources"]["limits"], c["resources"]["requests"]
    limit = cpu_quantity(limits["cpu"])
    assert limit == int(limit) >= 1, "whole CPUs: the downward API rounds a fraction up"
    assert requests["cpu"] == limits["cpu"] and requests["memory"] == limits["memory"], "Guaranteed QoS"
    settings = settings_of(c, monkeypatch, tmp_path)
    assert settings.threads_per_worker() == int(limit)
    if overlay == "cpu":
        assert settings.devices == ["cpu"] and c["image"] == "cfnet-service:cpu"


def test_the_image_is_an_overridable_kustomize_image() -> None:
    objects = manifests.render_variant(
        "cpu", images=[{"name": "cfnet-service", "newName": "registry.example/robots/cfnet", "newTag": "1.4.0-cpu"}]
    )
    assert container(objects)["image"] == "registry.example/robots/cfnet:1.4.0-cpu"


# ----------------------------------------------------------------------------- rollouts, services


@pytest.mark.parametrize("overlay", OVERLAYS)
def test_rollouts_keep_capacity_and_disruptions_take_one_pod(overlay: str) -> None:
    objects = rendered(overlay)
    deployment = one(objects, "Deployment")
    spec = deployment["spec"]
    assert spec["strategy"]["rollingUpdate"]["maxUnavailable"] == 0
    assert spec["strategy"]["rollingUpdate"]["maxSurge"] >= 1
    assert "replicas" not in spec, "the autoscaler owns the replica count"
    pod_labels = spec["template"]["metadata"]["labels"]
    assert spec["selector"]["matchLabels"].items() <= pod_labels.items()
    pdb = one(objects, "PodDisruptionBudget")
    assert pdb["spec"]["selector"]["matchLabels"].items() <= pod_labels.items()
    assert pdb["spec"]["maxUnavailable"] == 1
    if overlay == "keda":
        scaler = one(objects, "ScaledObject")["spec"]
        assert scaler["scaleTargetRef"]["name"] == "cfnet" and scaler["minReplicaCount"] >= 2
        assert not [o for o in objects if o["kind"] == "HorizontalPodAutoscaler"], "KEDA makes its own HPA"
    else:
        hpa = one(objects, "HorizontalPodAutoscaler")["spec"]
        assert hpa["scaleTargetRef"] == {"apiVersion": "apps/v1", "kind": "Deployment", "name": "cfnet"}
        assert hpa["minReplicas"] >= 2, "one pod could not roll or drain without losing capacity"


@pytest.mark.parametrize("overlay", OVERLAYS)
def test_services_http_clusterip_and_headless_grpc(overlay: str) -> None:
    objects = rendered(overlay)
    c = container(objects)
    pod_labels = one(objects, "Deployment")["spec"]["template"]["metadata"]["labels"]
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    http, grpc_svc = one(objects, "Service", "cfnet"), one(objects, "Service", "cfnet-grpc")
    assert http["spec"]["type"] == "ClusterIP" and "clusterIP" not in http["spec"]
    assert grpc_svc["spec"]["clusterIP"] == "None" and grpc_svc["spec"]["publishNotReadyAddresses"] is False
    for svc, name in ((http, "http"), (grpc_svc, "grpc")):
        assert svc["spec"]["selector"].items() <= pod_labels.items()
        (port,) = svc["spec"]["ports"]
        assert port["targetPort"] == name and port["port"] == ports[name]
    namespace = one(objects, "Deployment")["metadata"]["namespace"]
    target = f"dns:///cfnet-grpc.{namespace}.svc.cluster.local:{ports['grpc']}"
    docs = (REPO / "docs" / "k8s.md").read_text()
    assert target in docs and "round_robin" in docs, "docs/k8s.md shows the robots' target"


def test_the_client_accepts_the_documented_target() -> None:
    """The robots' target in docs/k8s.md is the headless Service's DNS name, and a client built as the
    docs build it reaches a server through gRPC's DNS resolver with round robin (no cluster here:
    127.0.0.1 stands in for the pod addresses the name resolves to; the channel really connects)."""
    from concurrent import futures

    import grpc
    from grpc_health.v1 import health, health_pb2, health_pb2_grpc

    from service.client.grpc_client import StereoClient, service_config

    docs = (REPO / "docs" / "k8s.md").read_text()
    objects = rendered("gpu")
    port = {p["name"]: p["containerPort"] for p in container(objects)["ports"]}["grpc"]
    namespace = one(objects, "Deployment")["metadata"]["namespace"]
    documented = set(re.findall(r"dns:///[A-Za-z0-9.-]+:\d+", docs))
    assert documented == {f"dns:///cfnet-grpc.{namespace}.svc.cluster.local:{port}"}, documented
    assert 'load_balancing="round_robin"' in docs
    assert service_config(load_balancing="round_robin")["loadBalancingConfig"] == [{"round_robin": {}}]

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=1))
    health_pb2_grpc.add_HealthServicer_to_server(health.HealthServicer(), server)
    local_port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    try:
        (target,) = documented
        local = re.sub(r"^dns:///[^:]+:\d+$", f"dns:///127.0.0.1:{local_port}", target)
        client = StereoClient(local, plaintext=True, load_balancing="round_robin")
        try:
            reply = health_pb2_grpc.HealthStub(client.channel).Check(
                health_pb2.HealthCheckRequest(service=""), timeout=60, wait_for_ready=True
            )
            assert reply.status == health_pb2.HealthCheckResponse.SERVING
        finally:
            client.close()
    finally:
        server.stop(grace=None)


# ----------------------------------------------------------------------------- monitoring, autoscaling


def test_prometheus_rule_is_the_rules_files() -> None:
    for overlay in OVERLAYS:
        rule = one(rendered(overlay), "PrometheusRule")
        assert rule["spec"]["groups"] == manifests.rule_groups()
    expressions = {
        r.get("record") or r["alert"]: r["expr"]
        for path in sorted((DEPLOY / "prometheus" / "rules").glob("*.yml"))
        for group in yaml.safe_load(path.read_text())["groups"]
        for r in group["rules"]
    }
    rendered_expressions = {
        r.get("record") or r["alert"]: r["expr"]
        for group in one(rendered("gpu"), "PrometheusRule")["spec"]["groups"]
        for r in group["rules"]
    }
    assert rendered_expressions == expressions and expressions
    assert manifests.gen_rules(check=True) == 0


def test_a_drifted_rule_object_is_caught(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    drifted = tmp_path / "prometheusrule.yaml"
    drifted.write_text(manifests.RULE_OBJECT.read_text().replace("> 2.5", "> 3.5", 1))
    monkeypatch.setattr(manifests, "RULE_OBJECT", drifted)
    assert manifests.gen_rules(check=True) == 1


@pytest.mark.parametrize("overlay", OVERLAYS)
def test_prometheus_scrapes_the_http_service_as_job_cfnet(overlay: str) -> None:
    objects = rendered(overlay)
    monitor = one(objects, "ServiceMonitor")["spec"]
    services = [
        o
        for o in objects
        if o["kind"] == "Service" and monitor["selector"]["matchLabels"].items() <= o["metadata"]["labels"].items()
    ]
    assert [s["metadata"]["name"] for s in services] == ["cfnet"], "one Service, named like the rules' job"
    assert "jobLabel" not in monitor, "the job label must stay the Service name"
    (endpoint,) = monitor["endpoints"]
    assert endpoint["port"] in {p["name"] for p in services[0]["spec"]["ports"]}
    assert endpoint["path"] in _app_routes()
    rules_text = "\n".join(p.read_text() for p in (DEPLOY / "prometheus" / "rules").glob("*.yml"))
    assert 'job="cfnet"' in rules_text


def _autoscaler_metrics(objects: list[dict[str, Any]]) -> set[str]:
    names: set[str] = set()
    for hpa in (o for o in objects if o["kind"] == "HorizontalPodAutoscaler"):
        names |= {m["pods"]["metric"]["name"] for m in hpa["spec"]["metrics"]}
    for scaled in (o for o in objects if o["kind"] == "ScaledObject"):
        for trigger in scaled["spec"]["triggers"]:
            names |= set(re.findall(r"\b(cfnet_[a-z_]+)\{", trigger["metadata"]["query"]))
    return names


def test_autoscalers_read_the_namespace_they_run_in(tmp_path: Path) -> None:
    """KEDA's PromQL and the mTLS secret name the namespace; moving the base moves them."""
    for overlay in ("keda", "gpu"):
        objects = rendered(overlay)
        namespace = one(objects, "Deployment")["metadata"]["namespace"]
        for ingress in (o for o in objects if o["kind"] == "Ingress"):
            secret = ingress["metadata"]["annotations"]["nginx.ingress.kubernetes.io/auth-tls-secret"]
            assert secret == f"{namespace}/cfnet-fleet-ca"
    for trigger in one(rendered("keda"), "ScaledObject")["spec"]["triggers"]:
        assert f'namespace="{namespace}"' in trigger["metadata"]["query"]
    copy = tmp_path / "k8s"
    shutil.copytree(DEPLOY / "k8s", copy)
    base = copy / "base" / "kustomization.yaml"
    base.write_text(base.read_text().replace("namespace: cfnet\n", "namespace: robots-prod\n", 1))
    objects = manifests.render(copy / "overlays" / "keda")
    for trigger in one(objects, "ScaledObject")["spec"]["triggers"]:
        assert 'namespace="robots-prod"' in trigger["metadata"]["query"]
    for ingress in (o for o in objects if o["kind"] == "Ingress"):
        assert ingress["metadata"]["annotations"]["nginx.ingress.kubernetes.io/auth-tls-secret"].startswith(
            "robots-prod/"
        )


@pytest.fixture(scope="module")
def live_metrics(tmp_path_factory: pytest.TempPathFactory) -> Iterator[set[str]]:
    """Metric family names in the /metrics of a real service (random weights, tiny warm-up)."""
    log = tmp_path_factory.mktemp("k8s-metrics") / "service.log"
    server = ServiceProcess(log, queue_size="8", max_batch_size="2")
    try:
        server.wait_ready(timeout=300)
        samples = parse_metrics(server.client.get("/metrics").text)
        yield {name for name, _ in samples}
    finally:
        server.stop()


def test_autoscaler_metrics_are_exported_by_the_service(live_metrics: set[str]) -> None:
    values_path = DEPLOY / "k8s" / "prometheus-adapter" / "values.yaml"
    adapter = yaml.safe_load(values_path.read_text())["rules"]["custom"]
    served = {rule["name"]["as"] for rule in adapter}
    series = {re.match(r"^([a-z_]+)\{", rule["seriesQuery"]).group(1) for rule in adapter}  # type: ignore[union-attr]
    hpa_metrics = _autoscaler_metrics(rendered("gpu"))
    keda_metrics = _autoscaler_metrics(rendered("keda"))
    assert "cfnet_queue_depth" in hpa_metrics and hpa_metrics == keda_metrics
    assert hpa_metrics <= served, "every HPA metric has an adapter rule"
    assert series | hpa_metrics <= live_metrics, f"not exported: {sorted((series | hpa_metrics) - live_metrics)}"
    for rule in adapter:
        assert re.fullmatch(rule["name"]["matches"], rule["name"]["as"])


# ----------------------------------------------------------------------------- network, ingress


@pytest.mark.parametrize("overlay", OVERLAYS)
def test_only_the_ingress_controller_and_prometheus_reach_the_pods(overlay: str) -> None:
    objects = rendered(overlay)
    pod_labels = one(objects, "Deployment")["spec"]["template"]["metadata"]["labels"]
    ports = {p["name"] for p in container(objects)["ports"]}
    (policy,) = [o for o in objects if o["kind"] == "NetworkPolicy"]
    spec = policy["spec"]
    assert spec["podSelector"]["matchLabels"].items() <= pod_labels.items()
    assert spec["policyTypes"] == ["Ingress", "Egress"] and spec["egress"] == []
    peers = {}
    for rule in spec["ingress"]:
        (peer,) = rule["from"]
        assert set(peer) == {"namespaceSelector", "podSelector"}, "a peer is a pod in a namespace, never a whole one"
        name = peer["podSelector"]["matchLabels"]["app.kubernetes.io/name"]
        peers[name] = {p["port"] for p in rule["ports"]}
        assert peers[name] <= ports
    assert peers == {"ingress-nginx": {"http", "grpc"}, "prometheus": {"http"}}


def _nginx_directive(text: str, name: str, location: str | None = None) -> str:
    if location is not None:
        start = text.index(f"location {location} {{")
        text = text[start : text.index("\n        }", start)]
    found = re.search(rf"^\s*{name}\s+([^;]+);", text, flags=re.M)
    assert found, f"{name} not in deploy/nginx ({location})"
    return found.group(1).strip()


def test_ingress_mirrors_the_nginx_edge() -> None:
    objects = rendered("gpu")
    template = (DEPLOY / "nginx" / "nginx.conf.template").read_text()
    mtls = (DEPLOY / "nginx" / "client-auth-on.conf").read_text()
    http, grpc_ing = one(objects, "Ingress", "cfnet-http"), one(objects, "Ingress", "cfnet-grpc")
    a_http, a_grpc = http["metadata"]["annotations"], grpc_ing["metadata"]["annotations"]
    prefix = "nginx.ingress.kubernetes.io/"
    assert a_http[prefix + "backend-protocol"] == "HTTP" and a_grpc[prefix + "backend-protocol"] == "GRPC"
    for a in (a_http, a_grpc):
        assert a[prefix + "auth-tls-verify-client"] == _nginx_directive(mtls, "ssl_verify_client") == "on"
        assert a[prefix + "auth-tls-verify-depth"] == _nginx_directive(mtls, "ssl_verify_depth")
        assert a[prefix + "limit-connections"] == _nginx_directive(template, "limit_conn cfnet_conn_per_client")
    rate = re.search(r"rate=(\d+)r/s", template)
    burst = re.search(r"burst=(\d+)", template)
    assert rate and burst
    assert a_http[prefix + "limit-rps"] == rate.group(1)
    assert int(a_http[prefix + "limit-rps"]) * int(a_http[prefix + "limit-burst-multiplier"]) == int(burst.group(1))
    body = _nginx_directive(template, "client_max_body_size")
    assert a_http[prefix + "proxy-body-size"] == body == f"{Settings.model_fields['max_upload_bytes'].default >> 20}m"
    assert a_http[prefix + "proxy-read-timeout"] + "s" == _nginx_directive(
        template, "proxy_read_timeout", "= /disparity"
    )
    assert float(a_http[prefix + "proxy-read-timeout"]) > Settings.model_fields["max_timeout_s"].default
    for notes, location, kind in ((a_http, "= /disparity", "proxy"), (a_grpc, "/cfnet.v1.", "grpc")):
        assert notes[prefix + "proxy-next-upstream"] == _nginx_directive(template, f"{kind}_next_upstream", location)
        tries = _nginx_directive(template, f"{kind}_next_upstream_tries", location)
        assert notes[prefix + "proxy-next-upstream-tries"] == tries
        budget = _nginx_directive(template, f"{kind}_next_upstream_timeout", location)
        assert notes[prefix + "proxy-next-upstream-timeout"] + "s" == budget
    assert a_grpc[prefix + "proxy-read-timeout"] + "s" == _nginx_directive(template, "grpc_read_timeout", "/cfnet.v1.")
    assert a_grpc[prefix + "proxy-body-size"] == _nginx_directive(template, "client_max_body_size", "/cfnet.v1.")
    http_paths = {p["path"]: p["backend"]["service"] for r in http["spec"]["rules"] for p in r["http"]["paths"]}
    grpc_paths = {p["path"]: p["backend"]["service"] for r in grpc_ing["spec"]["rules"] for p in r["http"]["paths"]}
    routes = _app_routes()
    assert "/disparity" in http_paths and set(http_paths) <= set(routes) | {"/docs"}
    assert "/metrics" not in http_paths, "per-pod metrics are for Prometheus only (nginx answers 404)"
    assert all(s == {"name": "cfnet", "port": {"name": "http"}} for s in http_paths.values())
    assert all(s == {"name": "cfnet-grpc", "port": {"name": "grpc"}} for s in grpc_paths.values())
    from service.wire.stubs import SERVICE_NAME

    assert f"/{SERVICE_NAME}" in grpc_paths and "/grpc.health.v1.Health" in grpc_paths
    for ingress in (http, grpc_ing):
        (tls,) = ingress["spec"]["tls"]
        assert tls["hosts"] == [r["host"] for r in ingress["spec"]["rules"]]


# ----------------------------------------------------------------------------- drain, for real


def test_readiness_goes_false_on_sigterm_while_accepted_requests_finish(tmp_path: Path) -> None:
    """What the preStop + grace period design relies on, in a real front-end (fake predictor):
    after SIGTERM the readiness probe never answers 200 again, the request in flight still
    gets its answer, and the process exits 0 well within the grace period."""
    c = container(rendered("gpu"))
    ready_path = c["readinessProbe"]["httpGet"]["path"]
    server = ServiceProcess(
        tmp_path / "service.log",
        argv=("-m", "tests.service.fakes.server"),
        fake_delay_s="4",
        warmup_height="64",
        warmup_width="64",
        shutdown_grace_s="60",
    )
    answers: list[int] = []
    try:
        server.wait_ready(timeout=120)
        assert httpx.get(server.url + ready_path, timeout=5).status_code == 200
        left, right = random_pair(64, 64, seed=3)

        def post() -> None:
            with httpx.Client(timeout=60) as client:
                answers.append(client.post(server.url + "/disparity", files=pair_files(left, right)).status_code)

        worker = threading.Thread(target=post)
        worker.start()
        end = time.monotonic() + 30
        while (
            parse_metrics(httpx.get(server.url + "/metrics", timeout=5).text).get(("cfnet_requests_in_flight", ()), 0.0)
            < 1
        ):
            assert time.monotonic() < end, "the request never got in flight"
            time.sleep(0.05)
        signalled = time.monotonic()
        server.proc.send_signal(signal.SIGTERM)
        time.sleep(0.2)  # the signal handler runs on the event loop
        probes: list[str] = []
        while server.proc.poll() is None and time.monotonic() - signalled < 30:
            try:
                probes.append(str(httpx.get(server.url + ready_path, timeout=2).status_code))
            except httpx.TransportError:
                probes.append("refused")
            time.sleep(0.1)
        worker.join(timeout=60)
        assert server.proc.wait(timeout=60) == 0
        took = time.monotonic() - signalled
    finally:
        server.stop()
    assert probes and "200" not in probes, probes
    assert answers == [200], "the request accepted before SIGTERM must finish"
    assert took < 60, f"exit took {took:.1f} s"
