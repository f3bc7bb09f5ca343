"""A real Prometheus (Debian's package) scraping a real lmap-server, and the monitoring files against it.

- ``promtool check config`` / ``check rules`` pass for docker/prometheus/ and for the Kubernetes
  ConfigMap's embedded scrape config;
- end to end: lmap-server with a tiny checkpoint on loopback ports, Prometheus with a generated config
  scraping it every second and loading docker/prometheus/alerts.yml, Acts driven from the Python client,
  then the Prometheus HTTP API answers a histogram_quantile over the scraped Act latency histogram, has
  the series, and evaluates every alert rule without error;
- every metric name that the Grafana dashboard and the alert rules use is on the live /metrics page
  (after the test provokes the events that create them: budget cuts, errors, ended episodes), except
  the counters of events a client cannot cause (executor restarts, panics, model errors), which must
  at least be documented in server/src/metrics.rs.

Needs ``prometheus`` and ``promtool`` (scripts/setup.sh installs Debian's prometheus package).
"""

from __future__ import annotations

import contextlib
import json
import math
import re
import subprocess
import time
import urllib.parse
import urllib.request

import numpy as np
import pytest
import yaml

from lmap_client.client import PlannerClient
from lmap_client.errors import DeadlineExceeded, InvalidArgument
from test_deploy_support import (
    DOCKER,
    ROOT,
    Server,
    exposed_families,
    free_port,
    make_checkpoint,
    metric_sum,
    require_tool,
)

RULES = DOCKER / "prometheus" / "alerts.yml"
DASHBOARD = DOCKER / "grafana" / "dashboards" / "lmap.json"
# Counters of events no client can provoke; they appear on /metrics at the first event.
EVENT_ONLY = {"lmap_executor_restarts_total", "lmap_panics_total", "lmap_model_errors_total"}
PROMQL_WORDS = {"le", "instance", "job", "up"}


def _promtool(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([require_tool("promtool"), *args], capture_output=True, text=True, timeout=60,
                          check=False)


def used_metric_names() -> dict[str, set[str]]:
    """Metric families referenced by the dashboard's and the rules' PromQL, by file."""
    def names(exprs):
        out = set()
        for e in exprs:
            for n in re.findall(r"\b(lmap_[a-z0-9_]+)", e):
                for suffix in ("_bucket", "_sum", "_count"):
                    if n.endswith(suffix) and not n.endswith("_total"):
                        n = n[: -len(suffix)]
                out.add(n)
        return out

    dash = json.loads(DASHBOARD.read_text())
    dash_exprs = [t["expr"] for p in dash["panels"] for t in p.get("targets", [])]
    dash_exprs += [v["definition"] for v in dash["templating"]["list"]]
    rules = yaml.safe_load(RULES.read_text())
    rule_exprs = [r["expr"] for g in rules["groups"] for r in g["rules"]]
    return {"dashboard": names(dash_exprs), "rules": names(rule_exprs)}


# ------------------------------------------------------------------------------------ promtool checks


def test_promtool_checks_config_and_rules(tmp_path):
    out = _promtool("check", "config", str(DOCKER / "prometheus" / "prometheus.yml"))
    assert out.returncode == 0, out.stdout + out.stderr
    assert "1 rule files found" in out.stdout + out.stderr
    out = _promtool("check", "rules", str(RULES))
    assert out.returncode == 0, out.stdout + out.stderr
    # The Kubernetes ConfigMap's scrape config, with the rules beside it as the ConfigMaps mount them.
    # Debian's prometheus is built without Kubernetes service discovery, so kubernetes_sd_configs is
    # swapped for a static target; the rest (relabelling, rule files, intervals) is checked as written.
    cm = yaml.safe_load((DOCKER / "k8s" / "prometheus-config.yaml").read_text())
    config = yaml.safe_load(cm["data"]["prometheus.yml"])
    for job in config["scrape_configs"]:
        assert job.pop("kubernetes_sd_configs")[0]["role"] == "pod"
        job["static_configs"] = [{"targets": ["10.0.0.1:9090"]}]
    (tmp_path / "prometheus.yml").write_text(yaml.safe_dump(config))
    (tmp_path / "alerts.yml").write_text(RULES.read_text())
    out = _promtool("check", "config", str(tmp_path / "prometheus.yml"))
    assert out.returncode == 0, out.stdout + out.stderr


def test_rules_cover_the_required_alerts():
    rules = yaml.safe_load(RULES.read_text())
    alerts = {r["alert"]: r for g in rules["groups"] for r in g["rules"]}
    wanted = {"LmapDeadlineOverrunRateHigh": "lmap_deadline_overruns_total",
              "LmapActLatencyP99OverBudget": "lmap_act_duration_seconds_bucket",
              "LmapSessionTableNearFull": "lmap_sessions_active",
              "LmapExecutorNotReady": "lmap_executor_restarts_total"}
    for name, metric in wanted.items():
        assert name in alerts and metric in alerts[name]["expr"], name
        assert alerts[name]["labels"]["severity"] in ("warning", "critical")
        assert alerts[name]["annotations"]["summary"]


def test_used_metric_names_are_documented():
    doc = (ROOT / "server" / "src" / "metrics.rs").read_text()
    documented = set(re.findall(r"^//! \| `(lmap_[a-z0-9_]+)`", doc, flags=re.MULTILINE))
    assert len(documented) > 20, "the doc table of server/src/metrics.rs moved?"
    for where, names in used_metric_names().items():
        assert names <= documented, f"{where} uses undocumented metrics: {sorted(names - documented)}"


# -------------------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    prometheus = require_tool("prometheus")
    d = tmp_path_factory.mktemp("prom")
    server = Server(make_checkpoint(d), d / "server.log", "--planner", "iterations=30")
    prom = None
    try:
        server.wait_serving()
        port = free_port()
        (d / "alerts.yml").write_text(RULES.read_text())
        (d / "prometheus.yml").write_text(yaml.safe_dump({
            "global": {"scrape_interval": "1s", "evaluation_interval": "1s"},
            "rule_files": ["alerts.yml"],
            "scrape_configs": [{"job_name": "lmap", "static_configs": [
                {"targets": [f"127.0.0.1:{server.metrics_port}"]}]}],
        }))
        with open(d / "prometheus.log", "wb") as log:
            prom = subprocess.Popen([prometheus, f"--config.file={d / 'prometheus.yml'}",
                                     f"--storage.tsdb.path={d / 'tsdb'}", f"--web.listen-address=127.0.0.1:{port}",
                                     "--storage.tsdb.retention.time=1h", "--log.level=warn"],
                                    stdout=log, stderr=subprocess.STDOUT)
        api = f"http://127.0.0.1:{port}/api/v1"
        deadline = time.monotonic() + 30
        while True:
            assert prom.poll() is None, (d / "prometheus.log").read_text()
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{port}/-/ready", timeout=1)
                break
            except OSError:
                assert time.monotonic() < deadline, "prometheus not ready:\n" + (d / "prometheus.log").read_text()
                time.sleep(0.2)
        # Prometheus scrapes its first round some time after /-/ready: drive only once it has.
        _wait_for(api, 'up{job="lmap"}', lambda r: float(r[0]["value"][1]) == 1.0, timeout=30)
        acts = _drive(server.address)
        yield {"server": server, "api": api, "acts": acts, "dir": d}
    finally:
        if prom is not None and prom.poll() is None:
            prom.terminate()
            try:
                prom.wait(timeout=15)
            except subprocess.TimeoutExpired:
                prom.kill()
                prom.wait()
        server.stop()


def _drive(address: str) -> int:
    """Acts over ~3 s: plain ones, budget-cut ones (1 ms budget, huge iteration cap), invalid ones."""
    acts = 0
    rng = np.random.default_rng(0)
    t_end = time.monotonic() + 3.0
    with PlannerClient(address) as client:
        while time.monotonic() < t_end or acts < 40:
            with client.episode(seed=acts, budget_ms=2000) as ep:
                obs = rng.normal(size=4).astype(np.float32)
                for _ in range(4):
                    ep.act(obs)
                    acts += 1
                # a cut (best so far at the deadline) or, at worst, no decision at all
                with contextlib.suppress(DeadlineExceeded):
                    ep.act(obs, budget_ms=1, max_iterations=100000)
                acts += 1
                with pytest.raises(InvalidArgument):
                    ep.act(np.zeros(3, dtype=np.float32))
                acts += 1
            time.sleep(0.05)
    return acts


def _query(api: str, promql: str) -> list[dict]:
    url = f"{api}/query?" + urllib.parse.urlencode({"query": promql})
    body = json.loads(urllib.request.urlopen(url, timeout=10).read())
    assert body["status"] == "success", body
    return body["data"]["result"]


def _wait_for(api: str, promql: str, predicate, timeout: float = 20.0) -> list[dict]:
    deadline = time.monotonic() + timeout
    while True:
        result = _query(api, promql)
        if result and predicate(result):
            return result
        assert time.monotonic() < deadline, f"no satisfying answer to {promql}: {result}"
        time.sleep(0.5)


def test_prometheus_scrapes_act_latency_histogram(stack):
    api, server = stack["api"], stack["server"]
    page = server.metrics()
    served = metric_sum(page, "lmap_act_duration_seconds_count")
    assert served == stack["acts"], (served, stack["acts"])
    # Prometheus has scraped the final count, then a quantile over the scraped buckets.
    _wait_for(api, "sum(lmap_act_duration_seconds_count)", lambda r: float(r[0]["value"][1]) == served)
    up = _query(api, 'up{job="lmap"}')
    assert [float(s["value"][1]) for s in up] == [1.0], up
    for q in (0.5, 0.99):
        result = _wait_for(api, f"histogram_quantile({q}, sum by (le) "
                                "(rate(lmap_act_duration_seconds_bucket{outcome=\"ok\"}[30s])))",
                           lambda r: math.isfinite(float(r[0]["value"][1])))
        value = float(result[0]["value"][1])
        assert 0.0 < value < 5.0, (q, value)
    # The per-phase histograms and counters made it too.
    for promql in ("sum(lmap_decisions_total)", "sum(lmap_act_queue_seconds_count)",
                   'sum(lmap_requests_total{rpc="Act",code="INVALID_ARGUMENT"})',
                   "sum(lmap_deadline_overruns_total)"):
        assert float(_query(api, promql)[0]["value"][1]) > 0, promql


def test_every_dashboard_and_rule_metric_is_on_the_live_page(stack):
    page = stack["server"].metrics()
    live = exposed_families(page)
    for where, names in used_metric_names().items():
        missing = sorted(names - live - EVENT_ONLY)
        assert not missing, f"{where} uses metrics not on the live /metrics page: {missing}"
    # What Prometheus stored under those names agrees with the page.
    body = json.loads(urllib.request.urlopen(f"{stack['api']}/label/__name__/values", timeout=10).read())
    stored = exposed_families("\n".join(f"{n} 0" for n in body["data"]))
    used = set().union(*used_metric_names().values())
    assert (used & live) - stored == set(), sorted((used & live) - stored)


def test_prometheus_evaluates_every_alert_rule(stack):
    api = stack["api"]
    want = {r["alert"] for g in yaml.safe_load(RULES.read_text())["groups"] for r in g["rules"]}
    deadline = time.monotonic() + 20
    while True:
        body = json.loads(urllib.request.urlopen(f"{api}/rules", timeout=10).read())
        rules = [r for g in body["data"]["groups"] for r in g["rules"]]
        evaluated = {r["name"]: r for r in rules if r.get("lastEvaluation", "").startswith("2")
                     and not r["lastEvaluation"].startswith("0001")}
        if set(evaluated) >= want:
            break
        assert time.monotonic() < deadline, f"rules not evaluated: {sorted(want - set(evaluated))}"
        time.sleep(0.5)
    bad = {n: r.get("lastError") for n, r in evaluated.items() if r["health"] != "ok"}
    assert not bad, bad
