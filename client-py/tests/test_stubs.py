"""The committed gRPC stubs (lmap_client/proto/) match proto/, and importing the package generates nothing."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

from lmap_client import _protogen

REPO_PROTO = Path(__file__).resolve().parents[2] / "proto"


def test_committed_stubs_match_the_repo_proto():
    assert _protogen.REPO_PROTO == REPO_PROTO
    stale = _protogen.differences(REPO_PROTO)
    assert not stale, (f"lmap_client/proto/{', '.join(stale)} differ from what proto/lmap/v1/planner.proto "
                       "generates: run `python -m lmap_client._protogen` and commit the result")
    from lmap_client.stubs import pb, pb_grpc

    assert pb.DESCRIPTOR.package == "lmap.v1" and hasattr(pb_grpc, "PlannerServicer")
    names = {m.name for m in pb.DESCRIPTOR.services_by_name["Planner"].methods}
    assert names == {"GetModelInfo", "StartEpisode", "Act", "EndEpisode", "ActStream"}
    text = (_protogen.OUT_DIR / "planner_pb2_grpc.py").read_text()
    assert "from . import planner_pb2" in text and "from lmap.v1" not in text  # relative imports


def test_a_proto_edit_makes_the_check_fail_until_regenerated(tmp_path):
    root = tmp_path / "proto"
    shutil.copytree(REPO_PROTO, root)
    out = tmp_path / "gen_stubs"
    shutil.copytree(_protogen.OUT_DIR, out, ignore=shutil.ignore_patterns("__pycache__"))
    assert _protogen.differences(root, out) == []

    proto = root / "lmap" / "v1" / "planner.proto"
    proto.write_text(proto.read_text().replace("message EndEpisodeRequest {\n",
                                               "message EndEpisodeRequest {\n  string test_only_note = 99;\n"))
    assert set(_protogen.differences(root, out)) == {"planner_pb2.py", "planner_pb2.pyi"}
    assert _protogen.main(["--check", "--proto-root", str(root), "--out", str(out)]) == 1
    assert _protogen.main(["--proto-root", str(root), "--out", str(out)]) == 0
    assert _protogen.differences(root, out) == []
    # the regenerated package imports and has the new field (in a subprocess: one descriptor pool per process)
    code = ("import gen_stubs.planner_pb2 as pb, gen_stubs.planner_pb2_grpc as g; "
            "assert 'test_only_note' in pb.EndEpisodeRequest.DESCRIPTOR.fields_by_name; assert g.PlannerStub")
    subprocess.run([sys.executable, "-c", code], cwd=tmp_path, check=True)


def test_importing_the_package_loads_no_environments_and_generates_nothing():
    # A fresh interpreter: what `import lmap_client` (and the client) pull in. No code generator: neither
    # lmap_client._protogen nor protoc (grpc itself looks for the grpc_tools package, and imports no more of it).
    code = """
import sys
def loaded(*prefixes):
    return sorted(m for m in sys.modules if m.startswith(prefixes))
import lmap_client
assert not loaded('gymnasium', 'mujoco', 'grpc', 'lmap_client.'), loaded('gymnasium', 'mujoco', 'grpc', 'lmap_')
import lmap_client.client
assert 'lmap_client.proto.planner_pb2' in sys.modules
unwanted = ('gymnasium', 'mujoco', 'lmap_client.envs', 'lmap_client._protogen', 'grpc_tools.')
assert not loaded(*unwanted), loaded(*unwanted)
import gymnasium
assert 'lmap/CurrencyExchange-v0' not in gymnasium.registry
import lmap_client.envs
assert 'lmap/CurrencyExchange-v0' in gymnasium.registry and 'lmap/HopperModNoise-v0' in gymnasium.registry
"""
    before = {p.name: p.stat().st_mtime_ns for p in _protogen.OUT_DIR.glob("*.py*")}
    subprocess.run([sys.executable, "-c", code], check=True)
    assert {p.name: p.stat().st_mtime_ns for p in _protogen.OUT_DIR.glob("*.py*")} == before
