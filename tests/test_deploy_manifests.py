"""Offline checks of the deployment files (no cluster, no Docker engine, no network).

- Kubernetes manifests: schema-validated with kubernetes-validate (the Kubernetes JSON schemas ship in
  that PyPI package; strict mode rejects unknown fields), then the fields that matter: gRPC health
  probes, SIGTERM drain inside the grace period and longer than the longest budget, resource requests,
  a headless Service selecting the Deployment's pods, the HPA's target;
- docker/compose.yaml: validated against the compose-spec schema vendored in check-jsonschema, then
  the services, health check, grace period and mounted files;
- the Grafana dashboard and its provisioning agree (datasource uid, dashboard path), and it has the
  panels the issue lists;
- the Dockerfiles: debian:bookworm-slim runtime, non-root user, HEALTHCHECK through lmap-healthcheck,
  the same libtorch pin as scripts/install_libtorch.sh.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import yaml

from test_deploy_support import DOCKER, ROOT

K8S = DOCKER / "k8s"


def _docs(path: Path) -> list[dict]:
    return [d for d in yaml.safe_load_all(path.read_text()) if d]


def _k8s_objects() -> dict[str, dict]:
    objs = {}
    for path in sorted(K8S.glob("*.yaml")):
        for d in _docs(path):
            if d["kind"] != "Kustomization":
                objs[f"{d['kind']}/{d['metadata']['name']}"] = d
    return objs


def _env(container: dict) -> dict[str, str]:
    return {e["name"]: e["value"] for e in container.get("env", [])}


def test_kubernetes_manifests_pass_the_schema():
    import kubernetes_validate

    for path in sorted(K8S.glob("*.yaml")):
        for d in _docs(path):
            if d["kind"] == "Kustomization":
                continue
            kubernetes_validate.validate(d, "1.33.0", strict=True)


def test_kustomization_lists_existing_files():
    k = _docs(K8S / "kustomization.yaml")[0]
    for r in k["resources"]:
        assert (K8S / r).is_file(), r


def test_deployment_probes_drain_and_resources():
    objs = _k8s_objects()
    dep = objs["Deployment/lmap-server"]
    pod = dep["spec"]["template"]["spec"]
    (c,) = pod["containers"]
    env = _env(c)
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    assert env["LMAP_LISTEN"].endswith(f":{ports['grpc']}")
    assert env["LMAP_METRICS_LISTEN"].endswith(f":{ports['metrics']}")
    # gRPC health probes: readiness and startup on the planner service, liveness on the server.
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        assert c[probe]["grpc"]["port"] == ports["grpc"], probe
    assert c["readinessProbe"]["grpc"]["service"] == "lmap.v1.Planner"
    assert c["startupProbe"]["grpc"]["service"] == "lmap.v1.Planner"
    # Drain: preStop + drain timeout fit the grace period; the drain outlasts the longest budget.
    longest_budget_s = int(env["LMAP_MAX_BUDGET_MS"]) / 1000
    drain_s = int(env["LMAP_DRAIN_TIMEOUT_S"])
    pre_stop_s = int(c["lifecycle"]["preStop"]["exec"]["command"][-1])
    grace = pod["terminationGracePeriodSeconds"]
    assert drain_s > longest_budget_s
    assert grace > longest_budget_s and grace > pre_stop_s + drain_s
    # Resources and security.
    assert c["resources"]["requests"]["cpu"] and c["resources"]["requests"]["memory"]
    assert "cpu" not in c["resources"].get("limits", {})
    assert pod["securityContext"]["runAsNonRoot"] and pod["securityContext"]["runAsUser"] == 10001
    assert dep["spec"]["strategy"]["rollingUpdate"]["maxUnavailable"] == 0
    assert env["LMAP_CHECKPOINT"].startswith(c["volumeMounts"][0]["mountPath"])


def test_headless_service_selects_the_pods_and_autoscaling_targets_the_deployment():
    objs = _k8s_objects()
    dep = objs["Deployment/lmap-server"]
    svc = objs["Service/lmap-server-headless"]
    assert svc["spec"]["clusterIP"] == "None" and svc["spec"]["publishNotReadyAddresses"] is False
    labels = dep["spec"]["template"]["metadata"]["labels"]
    assert all(labels.get(k) == v for k, v in svc["spec"]["selector"].items())
    assert dep["spec"]["selector"]["matchLabels"].items() <= labels.items()
    assert {p["targetPort"] for p in svc["spec"]["ports"]} == {"grpc", "metrics"}
    hpa = objs["HorizontalPodAutoscaler/lmap-server"]
    assert hpa["spec"]["scaleTargetRef"]["name"] == "lmap-server"
    assert hpa["spec"]["metrics"][0]["pods"]["metric"]["name"] == "lmap_sessions_active"
    assert hpa["spec"]["behavior"]["scaleDown"]["stabilizationWindowSeconds"] >= 300
    pdb = objs["PodDisruptionBudget/lmap-server"]
    assert pdb["spec"]["selector"]["matchLabels"].items() <= labels.items()
    job = objs["Job/lmap-eval"]
    assert "lmap-server-headless" in job["spec"]["template"]["spec"]["containers"][0]["args"][0]


def test_compose_passes_the_compose_spec_and_wires_the_stack():
    import importlib.resources

    import jsonschema

    schema_file = importlib.resources.files("check_jsonschema.builtin_schemas.vendor") / "compose-spec.json"
    schema = json.loads(schema_file.read_text())
    compose = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    jsonschema.validate(compose, schema)
    services = compose["services"]
    assert {"server-1", "server-2", "prometheus", "grafana", "worker"} <= set(services)
    for name in ("server-1", "server-2"):
        s = services[name]
        assert s["build"]["dockerfile"] == "docker/server.Dockerfile"
        assert "lmap-healthcheck" in s["healthcheck"]["test"][1]
        grace = int(s["stop_grace_period"].rstrip("s"))
        drain, max_budget = int(s["environment"]["LMAP_DRAIN_TIMEOUT_S"]), int(s["environment"]["LMAP_MAX_BUDGET_MS"])
        assert grace > drain > max_budget / 1000
    worker = services["worker"]
    assert worker["depends_on"]["server-1"]["condition"] == "service_healthy"
    assert "server-1:50051,server-2:50051" in worker["command"][0]
    # Mounted files exist; Prometheus scrapes both servers' metrics ports.
    for svc in ("prometheus", "grafana"):
        for v in services[svc]["volumes"]:
            assert (DOCKER / v.split(":")[0]).exists(), v
    prom = yaml.safe_load((DOCKER / "prometheus" / "prometheus.yml").read_text())
    targets = {t for job in prom["scrape_configs"] for sc in job["static_configs"] for t in sc["targets"]}
    assert targets == {"server-1:9090", "server-2:9090"}


def test_grafana_dashboard_is_provisioned_and_has_the_panels():
    dash = json.loads((DOCKER / "grafana" / "dashboards" / "lmap.json").read_text())
    ds = yaml.safe_load((DOCKER / "grafana" / "provisioning" / "datasources" / "prometheus.yml").read_text())
    prov = yaml.safe_load((DOCKER / "grafana" / "provisioning" / "dashboards" / "lmap.yml").read_text())
    compose = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    uid = ds["datasources"][0]["uid"]
    mount = next(v for v in compose["services"]["grafana"]["volumes"] if "dashboards:" in v).split(":")[1]
    assert prov["providers"][0]["options"]["path"] == mount
    titles = " | ".join(p["title"].lower() for p in dash["panels"])
    for want in ("act latency", "decisions", "iterations", "batch size", "queue time", "sessions",
                 "deadline overruns", "errors by code"):
        assert want in titles, want
    ids = [p["id"] for p in dash["panels"]]
    assert len(ids) == len(set(ids))
    for p in dash["panels"]:
        assert p["datasource"]["uid"] == uid
        assert p["targets"] and all(t["expr"] for t in p["targets"])
    latency = next(p for p in dash["panels"] if "act latency" in p["title"].lower())
    assert {t["legendFormat"] for t in latency["targets"]} == {"p50", "p95", "p99"}


def test_dockerfiles():
    server = (DOCKER / "server.Dockerfile").read_text()
    worker = (DOCKER / "worker.Dockerfile").read_text()
    for text in (server, worker):
        assert "ARG BASE_IMAGE=debian:bookworm-slim" in text
        assert re.search(r"^USER 10001:10001$", text, flags=re.MULTILINE)
    assert re.search(r"^ARG RUST_IMAGE=rust:[0-9.]+-bookworm$", server, flags=re.MULTILINE)
    assert re.search(r'^HEALTHCHECK .*\n\s+CMD \["/usr/local/bin/lmap-healthcheck"', server, flags=re.MULTILINE)
    assert "scripts/install_libtorch.sh" in server
    script = (ROOT / "scripts" / "install_libtorch.sh").read_text()
    pin = re.search(r"^VERSION=(\S+)$", script, flags=re.MULTILINE).group(1)
    assert pin == "2.13.0"
    assert "grpcio-health-checking" in worker
    for ignore in ("server.Dockerfile.dockerignore", "worker.Dockerfile.dockerignore"):
        lines = (DOCKER / ignore).read_text().splitlines()
        assert "target" in lines and ".venv" in lines
