"""Every panel of the shipped Grafana dashboard (docker/grafana/dashboards/lmap.json) against real data.

test_deploy_prometheus.py checks that the metric *names* the dashboard uses are on the live /metrics page;
this file checks every panel *query*: the real ``lmap-server`` serving the shipped default model
(``models/zoo/hopper-mod``) on free loopback ports, a real Prometheus (Debian's package) scraping its
/metrics every second, and a background load from the Python client that runs for as long as the queries
are asked: episodes of plain Acts (warm trees re-rooted: a wide ``reroot_tolerance``), budget-cut Acts
(an iteration cap far above what fits the budget), 1 ms Acts (deadline overruns), invalid observations
(INVALID_ARGUMENT) and Acts of an unknown episode (NOT_FOUND), each episode ended (a closed session).

Then, for every target of every panel, with the dashboard's template variables substituted the way Grafana
does (``$__rate_interval`` = 4 x the scrape interval, ``$instance`` = its All value and, separately, the one
scraped instance, regex-escaped), Prometheus' ``/api/v1/query`` must answer ``success`` with at least one
series that has a finite value (a histogram_quantile or a ratio of rates over an empty window is NaN: that
panel would be blank), and every ``{{label}}`` of the target's legend must be a label of those series. The
``instance`` variable's own query and the panels' datasource (the provisioned one) are checked too, and so
is every ``label="value"`` / ``label!="value"`` matcher: the value must be one the server writes (a misspelt
value in a ``!=`` matcher would match everything and still have data).

A target that cannot have data in such a run is listed in NO_DATA with the reason; it must then stay empty
(a stale entry fails). Skipped when ``prometheus`` is not installed (scripts/setup.sh installs it).
"""

from __future__ import annotations

import contextlib
import json
import math
import re
import shutil
import subprocess
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import yaml

from lmap_client.client import PlannerClient
from lmap_client.errors import DeadlineExceeded, EpisodeNotFound, InvalidArgument
from test_deploy_support import DOCKER, ROOT, Server, free_port

MODEL = ROOT / "models" / "zoo" / "hopper-mod"
DASHBOARD = DOCKER / "grafana" / "dashboards" / "lmap.json"
DATASOURCES = DOCKER / "grafana" / "provisioning" / "datasources" / "prometheus.yml"
JOB = "lmap"  # the job name of docker/prometheus/prometheus.yml
SCRAPE_S = 1
# Grafana: $__rate_interval = max($__interval + scrape interval, 4 x scrape interval), where the scrape
# interval is the datasource's timeInterval; the dashboard's 30 min range gives $__interval ~2 s, so 4 s here.
RATE_INTERVAL = f"{4 * SCRAPE_S}s"
INTERVAL = f"{2 * SCRAPE_S}s"
QUERY_TIMEOUT_S = 90.0  # for all targets together to have data (a slow 2-core machine)
SERVE_TIMEOUT_S = 180.0  # the hopper model loads and warms up in a debug build

# Panel title -> refId -> why that target has no series in this run (and must not have one).
NO_DATA: dict[str, dict[str, str]] = {}


# ------------------------------------------------------------------------------------------ the dashboard


def _panels(panels: list[dict]) -> list[dict]:
    """Every panel, rows' nested (collapsed) panels included; rows themselves have no query."""
    out = []
    for p in panels:
        if p.get("type") != "row":
            out.append(p)
        out += _panels(p.get("panels", []))
    return out


def dashboard_targets() -> list[tuple[dict, dict]]:
    """(panel, target) for every query target of the dashboard."""
    dash = json.loads(DASHBOARD.read_text())
    return [(p, t) for p in _panels(dash["panels"]) for t in p.get("targets", [])]


def grafana_regex_escape(value: str) -> str:
    """Grafana's prometheusSpecialRegexEscape: how a multi-value/All variable's value enters a PromQL regex."""
    return re.sub(r"([$^*{}\[\]'+?.()|])", r"\\\\\1", value.replace("\\", "\\\\\\\\"))


_VARIABLE = re.compile(r"\$\{(\w+)(?::\w+)?\}|\[\[(\w+)\]\]|\$(\w+)")


def substitute(expr: str, variables: dict[str, str]) -> str:
    """``expr`` with Grafana's $var / ${var} / [[var]] replaced; an unknown variable fails."""
    def one(m: re.Match) -> str:
        name = next(g for g in m.groups() if g)
        assert name in variables, f"{expr!r} uses ${name}, which neither Grafana nor the dashboard defines"
        return variables[name]
    return _VARIABLE.sub(one, expr)


def variable_sets(instance: str) -> dict[str, dict[str, str]]:
    """The template values a viewer can pick: every replica (All), or the one scraped here."""
    dash = json.loads(DASHBOARD.read_text())
    builtin = {"__rate_interval": RATE_INTERVAL, "__interval": INTERVAL, "__range": "30m", "__range_s": "1800"}
    names = [v["name"] for v in dash["templating"]["list"]]
    assert names == ["instance"], f"the dashboard's variables changed ({names}): teach this test their values"
    var = dash["templating"]["list"][0]
    assert var["includeAll"] and var["multi"]
    return {"All": {**builtin, "instance": var["allValue"]},
            instance: {**builtin, "instance": grafana_regex_escape(instance)}}


def test_every_panel_has_targets_with_known_variables_and_the_provisioned_datasource():
    datasources = yaml.safe_load(DATASOURCES.read_text())["datasources"]
    uids = {d["uid"] for d in datasources if d["type"] == "prometheus"}
    dash = json.loads(DASHBOARD.read_text())
    panels = _panels(dash["panels"])
    assert panels
    for p in panels:
        assert p.get("targets"), f"panel {p.get('title')!r} has no query"
        assert p["datasource"]["uid"] in uids, (p["title"], p["datasource"])
        refs = [t["refId"] for t in p["targets"]]
        assert len(set(refs)) == len(refs), (p["title"], refs)
        for t in p["targets"]:
            assert t["datasource"]["uid"] in uids, (p["title"], t["refId"], t["datasource"])
            for values in variable_sets("127.0.0.1:9090").values():
                assert "$" not in substitute(t["expr"], values)
    for v in dash["templating"]["list"]:
        assert v["datasource"]["uid"] in uids, v
    for title, refs in NO_DATA.items():
        have = {t["refId"] for p, t in dashboard_targets() if p["title"] == title}
        assert set(refs) <= have, f"NO_DATA names targets the dashboard lacks: {title} {sorted(set(refs) - have)}"


# --------------------------------------------------------------------------------------------- the stack


class Load(threading.Thread):
    """Episodes from the Python client until stopped; what happened is counted, a surprise is kept."""

    def __init__(self, address: str):
        super().__init__(daemon=True)
        self.address = address
        self.stop = threading.Event()
        self.one_round = threading.Event()
        self.counts = dict.fromkeys(("episodes", "acts", "budget_cut", "rerooted", "no_decision",
                                     "invalid_argument", "not_found"), 0)
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self._run()
        except BaseException as e:  # noqa: BLE001 - reported by the test
            self.error = e
        finally:
            self.one_round.set()

    def _run(self) -> None:
        rng = np.random.default_rng(0)
        c = self.counts
        with PlannerClient(self.address, timeout_s=60.0) as client:
            info = client.get_model_info()
            obs_dim, macro_len = int(info.obs_dim), int(info.macro_len)
            while not self.stop.is_set():
                # Small searches (the debug build on 2 cores). Executing the whole macro with a wide
                # tolerance re-roots the warm tree at every next Act.
                with client.episode(seed=c["episodes"], budget_ms=5000, max_iterations=4,
                                    execute_actions=macro_len, reroot_tolerance=1000.0) as ep:
                    obs = rng.normal(size=obs_dim).astype(np.float32)
                    for _ in range(3):
                        ep.act(obs)
                        c["acts"] += 1
                        c["rerooted"] += ep.last.stats.rerooted
                        c["budget_cut"] += ep.last.stats.budget_cut
                        obs = obs + rng.normal(scale=0.01, size=obs_dim).astype(np.float32)
                    # an iteration cap far above what fits: the search stops at the (soft) deadline
                    ep.act(obs, budget_ms=300, max_iterations=100000)
                    c["acts"] += 1
                    c["budget_cut"] += ep.last.stats.budget_cut
                    # 1 ms: cut at the hard deadline or no decision at all (both deadline overruns)
                    try:
                        ep.act(obs, budget_ms=1, max_iterations=100000)
                        c["budget_cut"] += ep.last.stats.budget_cut
                    except DeadlineExceeded:
                        c["no_decision"] += 1
                    c["acts"] += 1
                    with contextlib.suppress(InvalidArgument):
                        ep.act(np.zeros(obs_dim + 1, dtype=np.float32))
                        raise AssertionError("an observation of the wrong size was accepted")
                    c["invalid_argument"] += 1
                with contextlib.suppress(EpisodeNotFound):
                    client.act("no-such-episode", obs, timeout=30.0)
                    raise AssertionError("an Act of an unknown episode was answered")
                c["not_found"] += 1
                c["episodes"] += 1
                self.one_round.set()
                time.sleep(0.05)


def _get(url: str) -> dict:
    """A Prometheus API answer, the error ones (HTTP 400/422 with a JSON body) included."""
    try:
        return json.loads(urllib.request.urlopen(url, timeout=10).read())
    except urllib.error.HTTPError as e:
        body = e.read()
        try:
            return json.loads(body)
        except ValueError:
            return {"status": "error", "error": f"HTTP {e.code}: {body[:300]!r}"}


def _query(api: str, promql: str) -> dict:
    return _get(f"{api}/query?" + urllib.parse.urlencode({"query": promql}))


def _stop(proc: subprocess.Popen | None) -> None:
    if proc is not None and proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    prometheus = shutil.which("prometheus")
    if prometheus is None:
        pytest.skip("prometheus is not installed (scripts/setup.sh installs Debian's prometheus package)")
    d = Path(tmp_path_factory.mktemp("dashboard"))
    server = Server(MODEL, d / "server.log")
    prom = load = None
    try:
        server.wait_serving(SERVE_TIMEOUT_S)
        instance = f"127.0.0.1:{server.metrics_port}"
        port = free_port()
        (d / "prometheus.yml").write_text(yaml.safe_dump({
            "global": {"scrape_interval": f"{SCRAPE_S}s", "scrape_timeout": f"{SCRAPE_S}s"},
            "scrape_configs": [{"job_name": JOB, "metrics_path": "/metrics",
                                "static_configs": [{"targets": [instance]}]}],
        }))
        with open(d / "prometheus.log", "wb") as log:
            prom = subprocess.Popen([prometheus, f"--config.file={d / 'prometheus.yml'}",
                                     f"--storage.tsdb.path={d / 'tsdb'}", f"--web.listen-address=127.0.0.1:{port}",
                                     "--storage.tsdb.retention.time=1h", "--log.level=warn"],
                                    stdout=log, stderr=subprocess.STDOUT, cwd=d)
        api = f"http://127.0.0.1:{port}/api/v1"
        deadline = time.monotonic() + 60
        while True:
            assert prom.poll() is None, (d / "prometheus.log").read_text()
            body = None
            with contextlib.suppress(OSError):
                body = _query(api, f'up{{job="{JOB}"}}')
            if body and body["status"] == "success" and [s["value"][1] for s in body["data"]["result"]] == ["1"]:
                break
            assert time.monotonic() < deadline, "prometheus never scraped the server:\n" + (
                d / "prometheus.log").read_text()
            time.sleep(0.5)
        load = Load(server.address)
        load.start()
        assert load.one_round.wait(120), "the load made no round in 120 s"
        assert load.error is None, load.error
        yield {"api": api, "instance": instance, "load": load, "server": server, "dir": d}
    finally:
        if load is not None:
            load.stop.set()
            load.join(timeout=60)
        _stop(prom)
        server.stop()


# ------------------------------------------------------------------------------------------ the checks


def _legend_labels(target: dict) -> set[str]:
    return set(re.findall(r"\{\{\s*(\w+)\s*\}\}", target.get("legendFormat", "")))


def _verdict(target: dict, body: dict) -> tuple[str, str]:
    """('ok' | 'empty' | 'invalid', detail) for one query answer."""
    if body.get("status") != "success":
        return "invalid", f"{body.get('errorType')}: {body.get('error')}"
    result = body["data"]["result"]
    if body["data"]["resultType"] != "vector":
        return "invalid", f"a {body['data']['resultType']}, not an instant vector"
    finite = [s for s in result if math.isfinite(float(s["value"][1]))]
    if not finite:
        return "empty", f"{len(result)} series, none finite: {result[:3]}"
    missing = _legend_labels(target) - set().union(*(s["metric"] for s in result))
    if missing:
        return "invalid", f"legend {target['legendFormat']!r} names labels the series lack: {sorted(missing)}"
    return "ok", f"{len(result)} series"


def test_the_instance_variable_lists_the_scraped_server(stack):
    dash = json.loads(DASHBOARD.read_text())
    (var,) = dash["templating"]["list"]
    m = re.fullmatch(r"label_values\((.+),\s*(\w+)\)", var["definition"])
    assert m and var["query"]["query"] == var["definition"], var
    body = _get(f"{stack['api']}/label/{m.group(2)}/values?" + urllib.parse.urlencode({"match[]": m.group(1)}))
    assert body["status"] == "success", body
    assert body["data"] == [stack["instance"]], body


_SELECTOR = re.compile(r"\b(lmap_[a-z0-9_]+)\{([^}]*)\}")
_MATCHER = re.compile(r'(\w+)\s*(=|!=)\s*"([^"]*)"')


def test_every_label_matcher_of_the_dashboard_names_a_real_label_value(stack):
    """``code!="OK"`` or ``budget_cut="true"`` must name a value the server really writes: a misspelt value
    makes an equality matcher empty (caught below too) but an inequality matcher silently match everything."""
    api = stack["api"]
    assert stack["load"].one_round.is_set()
    wanted: dict[tuple[str, str], set[str]] = {}
    for _, target in dashboard_targets():
        for metric, matchers in _SELECTOR.findall(target["expr"]):
            for label, _, value in _MATCHER.findall(matchers):
                wanted.setdefault((metric, label), set()).add(value)
    assert wanted, "no label matchers found: did the dashboard's PromQL style change?"
    deadline = time.monotonic() + QUERY_TIMEOUT_S
    while True:  # until Prometheus has scraped what the load's first rounds wrote
        missing = {}
        for (metric, label), values in sorted(wanted.items()):
            body = _query(api, f'count by ({label}) ({{__name__="{metric}"}})')
            assert body["status"] == "success", body
            seen = {s["metric"].get(label, "") for s in body["data"]["result"]}
            if values - seen:
                missing[(metric, label)] = (sorted(values - seen), sorted(seen))
        if not missing or time.monotonic() > deadline:
            break
        time.sleep(1.0)
    assert not missing, f"label values the server does not write (wanted, seen): {missing}"


def test_every_dashboard_target_has_data(stack):
    api, load = stack["api"], stack["load"]
    checks = {}  # (panel title, refId, variable set) -> (panel, target, substituted PromQL)
    for panel, target in dashboard_targets():
        for label, values in variable_sets(stack["instance"]).items():
            checks[(panel["title"], target["refId"], label)] = (panel, target, substitute(target["expr"], values))
    panels = {title for title, _, _ in checks}
    targets = {(title, ref) for title, ref, _ in checks}
    expected_empty = {k for k in checks if k[1] in NO_DATA.get(k[0], {})}

    t0 = time.monotonic()
    verdicts: dict[tuple[str, str, str], tuple[str, str]] = {}
    pending = set(checks) - expected_empty
    while pending and time.monotonic() < t0 + QUERY_TIMEOUT_S:
        assert load.is_alive() and load.error is None, f"the load stopped: {load.error!r}"
        assert stack["server"].proc.poll() is None, "lmap-server exited:\n" + (stack["dir"] / "server.log").read_text()
        for key in sorted(pending):
            verdicts[key] = _verdict(checks[key][1], _query(api, checks[key][2]))
            if verdicts[key][0] != "empty":  # ok, or invalid (asking again would not help)
                pending.discard(key)
        if pending:
            time.sleep(1.0)
    waited = time.monotonic() - t0
    # The justified empty ones, asked last (after the load ran the longest): still empty.
    for key in sorted(expected_empty):
        verdicts[key] = _verdict(checks[key][1], _query(api, checks[key][2]))
    load.stop.set()
    load.join(timeout=60)
    assert load.error is None, f"the load failed: {load.error!r}"

    # A target must answer with data; a justified one (NO_DATA) must still be a valid query, and empty.
    failures = [f"{title} [{ref}] ($instance={label}): {verdict}: {detail}\n    {checks[(title, ref, label)][2]}"
                for (title, ref, label), (verdict, detail) in sorted(verdicts.items())
                if verdict == "invalid" or (verdict == "empty" and (title, ref, label) not in expected_empty)]
    stale = sorted({(t, r) for (t, r, label) in expected_empty if verdicts[(t, r, label)][0] == "ok"})
    print(f"\n{len(panels)} panels, {len(targets)} targets, {len(checks)} queries; all answered in {waited:.1f} s; "
          f"load: {load.counts}")
    for (title, ref, label), (verdict, detail) in sorted(verdicts.items()):
        print(f"  {verdict:7} {title} [{ref}] ($instance={label}): {detail}")
    assert not stale, f"NO_DATA lists targets that have data now (remove them): {stale}"
    assert not failures, "dashboard targets without data or invalid:\n" + "\n".join(failures)
    # The load really did what the panels show.
    c = load.counts
    assert c["episodes"] >= 1 and c["budget_cut"] >= 1 and c["rerooted"] >= 1, c
    assert c["invalid_argument"] >= 1 and c["not_found"] >= 1, c
