"""Stub generation from proto/: fresh after install, regenerated when the .proto changes, relative imports."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from lmap_client import _protogen

REPO_PROTO = Path(__file__).resolve().parents[2] / "proto"


def test_installed_stubs_match_the_repo_proto():
    assert _protogen.source_root() == REPO_PROTO
    assert _protogen.is_fresh()
    assert (_protogen.OUT_DIR / "STAMP").read_text().strip() == _protogen.digest(REPO_PROTO)
    from lmap_client.stubs import pb, pb_grpc

    assert pb.DESCRIPTOR.package == "lmap.v1" and hasattr(pb_grpc, "PlannerServicer")
    names = {m.name for m in pb.DESCRIPTOR.services_by_name["Planner"].methods}
    assert names == {"GetModelInfo", "StartEpisode", "Act", "EndEpisode", "ActStream"}


def test_regenerates_when_the_proto_changes(tmp_path, monkeypatch):
    root = tmp_path / "proto"
    shutil.copytree(REPO_PROTO, root)
    out = tmp_path / "gen_stubs"
    monkeypatch.setenv("LMAP_PROTO_ROOT", str(root))
    assert _protogen.source_root() == root
    assert _protogen.ensure(out) is True
    assert _protogen.ensure(out) is False  # fresh: nothing to do
    text = (out / "planner_pb2_grpc.py").read_text()
    assert "from . import planner_pb2" in text and "from lmap.v1" not in text
    assert (out / "src" / "lmap" / "v1" / "planner.proto").read_bytes() == (root / "lmap/v1/planner.proto").read_bytes()
    stamp = (out / "STAMP").read_text()

    proto = root / "lmap" / "v1" / "planner.proto"
    proto.write_text(proto.read_text().replace("message EndEpisodeRequest {\n",
                                               "message EndEpisodeRequest {\n  string test_only_note = 99;\n"))
    assert not _protogen.is_fresh(root, out)
    assert _protogen.ensure(out) is True
    assert (out / "STAMP").read_text() != stamp
    # the regenerated package imports and has the new field (in a subprocess: one descriptor pool per process)
    code = ("import gen_stubs.planner_pb2 as pb, gen_stubs.planner_pb2_grpc as g; "
            "assert 'test_only_note' in pb.EndEpisodeRequest.DESCRIPTOR.fields_by_name; assert g.PlannerStub")
    subprocess.run([sys.executable, "-c", code], cwd=tmp_path, check=True)


def test_no_proto_and_no_stubs_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("LMAP_PROTO_ROOT", str(tmp_path / "missing"))
    monkeypatch.setattr(_protogen, "PACKAGE_DIR", tmp_path / "pkg")  # no repo proto/ beside it either
    assert _protogen.source_root() is None
    with pytest.raises(ImportError, match="LMAP_PROTO_ROOT"):
        _protogen.ensure(tmp_path / "out")
    # an installed wheel: stubs present, no proto tree -> used as they are
    out = tmp_path / "wheel_stubs"
    shutil.copytree(_protogen.OUT_DIR, out, ignore=shutil.ignore_patterns(".lock", "__pycache__"))
    assert _protogen.ensure(out) is False
