"""The committed gRPC stubs: current with proto/ (what make lint checks), importable, the service's name."""

from __future__ import annotations

import importlib
from pathlib import Path

from service.wire import proto_gen
from service.wire.stubs import SERVICE_NAME, pb


def test_generated_stubs_are_current_and_import(tmp_path: Path) -> None:
    generated = proto_gen.generate(out_root=tmp_path)
    assert {p.name for p in generated if p.name != "__init__.py"} == {
        "stereo_depth_pb2.py",
        "stereo_depth_pb2.pyi",
        "stereo_depth_pb2_grpc.py",
    }
    for fresh in generated:
        in_tree = proto_gen.REPO / fresh.relative_to(tmp_path)
        assert in_tree.read_bytes() == fresh.read_bytes(), f"{in_tree} is stale: run make proto"
    assert proto_gen.stale_files() == []
    assert proto_gen.main(["--check"]) == 0
    grpc_module = importlib.import_module("service.wire.pb.cfnet.v1.stereo_depth_pb2_grpc")
    assert hasattr(grpc_module, "StereoDepthServiceStub")
    assert SERVICE_NAME == "cfnet.v1.StereoDepthService"
    assert set(pb.DESCRIPTOR.services_by_name[SERVICE_NAME.split(".")[-1]].methods_by_name) == {
        "Predict",
        "PredictSequence",
        "StreamPredict",
        "GetModelInfo",
    }


def test_a_stale_stub_is_found(tmp_path: Path) -> None:
    """The freshness check of make lint sees a hand edit (the generated text is compared byte for byte)."""
    repo = tmp_path / "repo"
    (repo / "proto").mkdir(parents=True)
    for source in proto_gen.proto_files():
        target = repo / "proto" / source.relative_to(proto_gen.PROTO_ROOT)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(source.read_bytes())
    proto_gen.write(repo)
    assert proto_gen.stale_files(repo) == []
    stub = repo / "service" / "wire" / "pb" / "cfnet" / "v1" / "stereo_depth_pb2.pyi"
    stub.write_text(stub.read_text() + "# edited by hand\n")
    assert proto_gen.stale_files(repo) == ["service/wire/pb/cfnet/v1/stereo_depth_pb2.pyi"]
