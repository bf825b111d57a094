"""ONNX export: the rewrites keep the network's numbers; ONNX Runtime agrees with PyTorch on the
authors' fixture (flip-tolerant, on every CPU; the fixture's own tier is reported) and within 0.05 px
on the motorcycle pair with the shipped weights; OpenVINO runs the export; the numpy
pre/post-processing, Triton and TensorRT helpers do what they say."""

from __future__ import annotations

import copy
import itertools
import json
import logging
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from model import cost_volume as cv
from model.cfnet import CFNet
from model.layers import avg_pool_by_reshape, spp_windows, spp_windows_symbolic
from tests.fakes import OnnxExports
from tests.model.fakes import fixture_failures

log = logging.getLogger(__name__)


def _fixture_tools(shared_dir: Path):  # type: ignore[no-untyped-def]
    sys.path.insert(0, str(shared_dir))
    import check_fixture

    return check_fixture


@pytest.fixture(scope="module")
def fixture_net(shared_dir: Path) -> CFNet:
    net = CFNet()
    _fixture_tools(shared_dir).fill_model(net)
    return net.eval()


def _session(path: Path, threads: int = 2):  # type: ignore[no-untyped-def]
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


# The fixture's outputs by case: (final, 1/4, 1/8) disparities, B×H×W px, in check_fixture's order.
OUTPUT_NAMES = ("out0_disp_s2_final", "out1_disp_s3", "out2_disp_s4")
FixtureOutputs = dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]

#: Flip-tolerant agreement of two float32 runs of the fixture network (another runtime, another CPU's
#: kernels), per check_fixture output. The fixture's weights are near random: its cost distributions
#: are flat, and on p128x320 a 1-ulp change of the *inputs* in PyTorch itself moves one 1/4-stage
#: hypothesis plane at one pixel in 3 of 8 draws, and that one plane moves 3-4 % of the 1/4 output by
#: more than 0.05 px, 7-14 % of the final output and up to 2.2 % of it by more than 0.5 px (more than
#: check_fixture's tolerant tier allows). Measured (docs/export.md, "The authors' fixture is
#: ill-conditioned"): over every pair of 11 float32 runs and the fixture (on the AMD EPYC, AVX2: PyTorch's
#: reference order, rewritten and fast paths with 1 and 2 threads, ONNX Runtime at its optimisation
#: levels, OpenVINO), the worst was 1/8 mean 3.4e-4 px, max 6.7e-3 px; 1/4
#: median 4.3e-4 px, mean 0.019 px, 0.83 % > 0.5 px; final median 3.3e-3 px, mean 0.064 px, 3.1 % >
#: 0.5 px. The limits leave 3x or more; a systematic error fails them by far (a Mish off by 1e-5
#: relative: 1/8 mean 3.6e-3 px; the range resized with align_corners=False, the learned range scalars
#: dropped, the first plane ceil'ed, BN eps 1e-3, softmax logits x1.01: most pixels > 0.5 px off).
AGREEMENT = {
    "out2_disp_s4": {"mean_abs": 2e-3, "max_abs": 2e-2},
    "out1_disp_s3": {"median_abs": 1e-2, "mean_abs": 0.1, "frac_gt_0.5": 0.05},
    "out0_disp_s2_final": {"median_abs": 2e-2, "mean_abs": 0.25, "frac_gt_0.5": 0.1},
}


def _fixture_inputs(shared_dir: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    fx = np.load(shared_dir / "public_fixture.npz")
    return {c: (fx[f"{c}__left"], fx[f"{c}__right"]) for c in json.loads(str(fx["meta_json"]))["cases"]}


def _replay(shared_dir: Path, outputs: FixtureOutputs):  # type: ignore[no-untyped-def]
    """An ``infer`` for check_fixture that returns outputs computed beforehand (found by their inputs)."""
    inputs = _fixture_inputs(shared_dir)

    def infer(_: CFNet, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, ...]:
        (case,) = [c for c, (lf, rt) in inputs.items() if np.array_equal(lf, left) and np.array_equal(rt, right)]
        return tuple(torch.from_numpy(o) for o in outputs[case])

    return infer


def _disagreements(got: FixtureOutputs, ref: FixtureOutputs) -> tuple[list[str], dict[str, dict[str, dict]]]:
    """(what exceeds :data:`AGREEMENT`, the statistics per case and output)."""
    failures: list[str] = []
    table: dict[str, dict[str, dict]] = {}
    for case, outs in got.items():
        table[case] = {}
        for name, a, b in zip(OUTPUT_NAMES, outs, ref[case], strict=True):
            assert a.shape == b.shape, (case, name, a.shape, b.shape)
            d = np.abs(a.astype(np.float64) - b.astype(np.float64))
            st = {
                "max_abs": float(d.max()),
                "mean_abs": float(d.mean()),
                "median_abs": float(np.median(d)),
                "frac_gt_0.5": float((d > 0.5).mean()),
            }
            table[case][name] = st
            failures += [f"{case}/{name}: {k}={st[k]:.4g} > {lim}" for k, lim in AGREEMENT[name].items() if st[k] > lim]
    return failures, table


@pytest.fixture(scope="module")
def rewritten_on_fixture(shared_dir: Path, fixture_net: CFNet) -> FixtureOutputs:
    """The exporter-friendly network (the function the export holds) in PyTorch on the fixture's cases."""
    # Module fixtures are set up before conftest's autouse thread count: set it here (it moves planes).
    torch.set_num_threads(int(os.environ.get("CFNET_TEST_THREADS", "2")))
    net = copy.deepcopy(fixture_net)
    net.set_export_friendly(True)
    net.batch_siamese = True
    outputs = {}
    with torch.inference_mode():
        for case, (left, right) in _fixture_inputs(shared_dir).items():
            out = net.infer(torch.from_numpy(left), torch.from_numpy(right))
            outputs[case] = (out.disparity.numpy(), out.disparity_s3.numpy(), out.disparity_s4.numpy())
    return outputs


# ----------------------------------------------------------------------------- the rewrites, in PyTorch


def test_one_exp_mish_is_mish() -> None:
    from model.layers import mish, mish_one_exp

    x = torch.cat((torch.linspace(-100, 100, 20001), torch.randn(10000) * 4, torch.tensor([19.99, 20.0, 20.01, 88.0])))
    torch.testing.assert_close(mish_one_exp(x), mish(x), rtol=2e-6, atol=2e-6)
    x64 = x.double()
    exact = (x64 * torch.tanh(F.softplus(x64))).float()
    assert (mish_one_exp(x) - exact).abs().max() <= 4e-6


def test_symbolic_spp_windows_equal_the_linspace_rule() -> None:
    for h, w in itertools.product(range(2, 97), range(2, 97)):
        assert spp_windows_symbolic(h, w) == spp_windows(h, w), (h, w)


@pytest.mark.parametrize(("h", "w"), [(2, 4), (4, 10), (12, 39), (16, 30), (7, 5)])
def test_avg_pool_by_reshape_equals_avg_pool2d(h: int, w: int) -> None:
    torch.manual_seed(0)
    x = torch.randn(2, 16, h, w)
    for kh, kw in spp_windows(h, w):
        ref = F.avg_pool2d(x, (kh, kw), stride=(kh, kw))
        got = avg_pool_by_reshape(x, kh, kw)
        assert got.shape == ref.shape
        torch.testing.assert_close(got, ref, rtol=0, atol=1e-6)  # the sum order of a window may differ


@pytest.mark.parametrize(
    ("b", "c", "groups", "h", "w", "d"), [(2, 160, 40, 4, 12, 32), (1, 320, 40, 2, 4, 8), (2, 8, 2, 3, 5, 8)]
)
def test_gather_volumes_equal_the_reference_volumes(b: int, c: int, groups: int, h: int, w: int, d: int) -> None:
    """Including planes beyond the map width (d ≥ W: all zero in both)."""
    torch.manual_seed(1)
    left, right = torch.randn(b, c, h, w), torch.randn(b, c, h, w)
    ref, got = cv.build_gwc_volume(left, right, d, groups), cv.build_gwc_volume_gather(left, right, d, groups)
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-6)
    assert torch.equal(got == 0, ref == 0)  # the invalid columns are exact zeros
    ref_c, got_c = cv.build_concat_volume(left, right, d), cv.build_concat_volume_gather(left, right, d)
    assert torch.equal(got_c, ref_c)  # pure copies


def test_gather_warp_equals_the_reference_warp() -> None:
    torch.manual_seed(2)
    left, right = torch.randn(3, 6, 5, 9), torch.randn(3, 6, 5, 9)
    samples = torch.randint(0, 12, (3, 7, 5, 9)).float()  # also beyond the width
    (wa, la), (wb, lb) = cv.warp_right(left, right, samples), cv.warp_right_gather(left, right, samples)
    assert torch.equal(wa, wb) and torch.equal(la, lb)
    gw, cat = torch.randn(3, 8, 5, 9), torch.randn(3, 4, 5, 9)
    ref = cv.build_cascade_volume(gw, gw.roll(1, 3), cat, cat.roll(2, 3), samples, 4)
    got = cv.build_cascade_volume(gw, gw.roll(1, 3), cat, cat.roll(2, 3), samples, 4, gather=True)
    assert torch.equal(got, ref)


def test_rewritten_network_passes_the_conformance_check(
    shared_dir: Path, fixture_net: CFNet, rewritten_on_fixture: FixtureOutputs
) -> None:
    """The exporter-friendly network in PyTorch, against the authors' fixture, with the criteria
    tests/model/test_cfnet.py applies to the reference op order on this machine."""
    tools = _fixture_tools(shared_dir)
    report = tools.check_against_fixture(
        fixture_net, _replay(shared_dir, rewritten_on_fixture), str(shared_dir / "public_fixture.npz"), fill=False
    )
    failures = fixture_failures(report, "the export-friendly network in PyTorch")
    assert not failures, failures


# ----------------------------------------------------------------------------- the export


def test_export_names_dynamic_axes_and_metadata(onnx_exports: OnnxExports) -> None:
    import onnx

    path = onnx_exports.path("fixture")
    model = onnx.load_model(str(path), load_external_data=False)
    assert {o.domain: o.version for o in model.opset_import}[""] == 18

    def dims(v: onnx.ValueInfoProto) -> list[str | int]:
        return [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]

    assert [i.name for i in model.graph.input] == ["left", "right"]
    names = ["disparity", "uncertainty", "disparity_s3", "uncertainty_s3", "disparity_s4", "uncertainty_s4"]
    assert [o.name for o in model.graph.output] == names
    batch, h, w = dims(model.graph.input[0])[0], dims(model.graph.input[0])[2], dims(model.graph.input[0])[3]
    assert all(isinstance(x, str) for x in (batch, h, w)) and len({batch, h, w}) == 3  # nothing fixed by tracing
    for o in model.graph.output:
        assert dims(o) == [batch, h, w], o.name
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["cfnet.max_disparity"] == "256" and meta["cfnet.activation"] == "mish"
    assert meta["cfnet.weights_id"].startswith("fixture-") and meta["cfnet.opset"] == "18"
    assert meta["cfnet.outputs"] == ",".join(names) and meta["cfnet.input_multiple"] == "32"
    assert json.loads(meta["cfnet.normalization"])["mean"] == [0.485, 0.456, 0.406]
    # The rewrites are what the graph holds: a row Gather per volume, no ScatterND, no AveragePool.
    ops = {n.op_type for n in model.graph.node}
    assert {"Gather", "Conv", "ConvTranspose"} <= ops and not ops & {"ScatterND", "AveragePool", "GatherElements"}


def test_onnxruntime_agrees_with_pytorch_on_the_authors_fixture(
    shared_dir: Path, fixture_net: CFNet, onnx_exports: OnnxExports, rewritten_on_fixture: FixtureOutputs
) -> None:
    """The export in ONNX Runtime (CPU, the backend's ORT_ENABLE_ALL) on the fixture's three cases.

    Asserted, on every CPU: the flip-tolerant :data:`AGREEMENT` with this project's PyTorch output on
    the same machine (the exporter-friendly network: the function the graph holds) and with the
    authors' outputs. Reported, not asserted: check_fixture's tolerant tier, which on p128x320 is a draw
    of the CPU's float rounding (on the AMD EPYC, AVX2, ONNX Runtime at ORT_ENABLE_ALL moves two
    1/4-stage planes and misses it, at the lower levels it moves none and passes; PyTorch's own
    reference order misses it there too; on the AMX Xeon both passed). The real pair with trained
    weights is held tight in test_motorcycle_shipped_weights_within_0_05_px_of_pytorch.
    """
    tools = _fixture_tools(shared_dir)
    session = _session(onnx_exports.path("fixture"))
    got: FixtureOutputs = {}
    for case, (left, right) in _fixture_inputs(shared_dir).items():
        outs = session.run(None, {"left": left, "right": right})
        assert all(np.isfinite(o).all() for o in outs), case
        got[case] = (outs[0], outs[2], outs[4])  # disparity, disparity_s3, disparity_s4

    fx = np.load(shared_dir / "public_fixture.npz")
    assert tuple(tools.OUTPUT_NAMES) == OUTPUT_NAMES
    authors: FixtureOutputs = {
        c: (fx[f"{c}__{OUTPUT_NAMES[0]}"], fx[f"{c}__{OUTPUT_NAMES[1]}"], fx[f"{c}__{OUTPUT_NAMES[2]}"]) for c in got
    }
    vs_torch, torch_stats = _disagreements(got, rewritten_on_fixture)
    vs_authors, authors_stats = _disagreements(got, authors)
    for case in got:
        log.info("ONNX Runtime vs PyTorch (same machine), %s: %s", case, torch_stats[case])
        log.info("ONNX Runtime vs the authors' outputs, %s: %s", case, authors_stats[case])

    # The fixture's tier, reported (docs/export.md has the numbers per CPU).
    report = tools.check_against_fixture(
        fixture_net, _replay(shared_dir, got), str(shared_dir / "public_fixture.npz"), fill=False
    )
    assert not any("shape" in f or "non-finite" in f for f in report["failures"]), report["failures"]
    if report["passed"]:
        log.info("ONNX Runtime reaches check_fixture's tolerant tier on this CPU (exact: %s)", report["exact"])
    else:
        log.warning(
            "ONNX Runtime misses check_fixture's tolerant tier on this CPU (float rounding flipped integer "
            "planes of the near-random fixture; reported, not asserted): %s",
            report["failures"],
        )

    assert not vs_torch, ("ONNX Runtime vs PyTorch on this machine", vs_torch)
    assert not vs_authors, ("ONNX Runtime vs the authors' outputs", vs_authors)


def test_onnxruntime_takes_tall_sizes_and_batches(fixture_net: CFNet, onnx_exports: OnnxExports) -> None:
    """Sizes the fixture lacks (H > W, H = W, batch 3): the graph holds no size of the example it was traced at.

    Compared on the continuous 1/8 stage (random inputs make the integer planes flip-prone), and
    each pair of the batch against itself alone.
    """
    session = _session(onnx_exports.path("fixture"))
    torch.manual_seed(3)
    for shape in [(3, 3, 128, 64), (1, 3, 96, 96)]:
        left, right = torch.randn(shape), torch.randn(shape)
        outs = session.run(None, {"left": left.numpy(), "right": right.numpy()})
        with torch.inference_mode():
            ref = fixture_net.infer(left, right)
        assert all(o.shape == (shape[0], shape[2], shape[3]) for o in outs)
        assert np.abs(outs[4] - ref.disparity_s4.numpy()).max() < 5e-3, shape
        alone = session.run(None, {"left": left[-1:].numpy(), "right": right[-1:].numpy()})
        assert np.abs(alone[4][0] - outs[4][-1]).max() < 1e-3


@pytest.fixture(scope="module")
def motorcycle() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from skimage.data import stereo_motorcycle

    left, right, gt = stereo_motorcycle()
    return left, right, np.where(np.isfinite(gt) & (gt > 0), gt, 0).astype(np.float32)


def test_motorcycle_shipped_weights_within_0_05_px_of_pytorch(
    onnx_exports: OnnxExports, motorcycle: tuple[np.ndarray, np.ndarray, np.ndarray]
) -> None:
    """The issue's second check, through the onnxruntime backend's own pre/post-processing."""
    from model.backends import ExportedPredictor, RuntimeConfig
    from model.metrics import error_counts
    from model.predictor import Predictor, PredictorConfig

    left, right, gt = motorcycle
    runtime = ExportedPredictor(RuntimeConfig("onnxruntime", str(onnx_exports.path("shipped")), num_threads=2))
    assert (runtime.max_disparity, runtime.activation) == (96, "relu")  # from the checkpoint's metadata
    got = runtime.predict(left, right)
    torch_out = {}
    for optimize in (False, True):  # the reference op order and the service's fast path
        p = Predictor(
            PredictorConfig(
                checkpoint="weights/cfnet_synthetic.fp16.pt",
                max_disparity=None,
                activation=None,
                num_threads=2,
                optimize=optimize,
            )
        )
        assert p.weights_id == runtime.weights_id
        torch_out[optimize] = p.predict(left, right).disparity
    epe_gt = {
        name: error_counts(d, gt).metrics()["epe"]
        for name, d in (
            ("onnxruntime", got.disparity),
            ("torch reference", torch_out[False]),
            ("torch fast", torch_out[True]),
        )
    }
    for optimize, ref in torch_out.items():
        diff = np.abs(got.disparity - ref)
        log.info(
            "motorcycle, ONNX Runtime vs torch (%s): EPE %.4f px, max %.3f px, %.3f %% > 0.05 px; EPE vs GT %s",
            "fast" if optimize else "reference",
            diff.mean(),
            diff.max(),
            100 * (diff > 0.05).mean(),
            epe_gt,
        )
        assert diff.mean() < 0.05, (optimize, diff.mean())
        # Trained weights have peaked distributions: a rounding flip stays local (round one's weights on
        # the AMX Xeon: 0.16 % of pixels > 0.05 px; round two's on the AMD EPYC: none, max 0.001 px).
        assert (diff > 0.5).mean() < 0.01, (optimize, (diff > 0.5).mean())
    assert abs(epe_gt["onnxruntime"] - epe_gt["torch reference"]) < 0.05, epe_gt
    assert np.isnan(got.disparity_s3).all()  # exported without the stages: said so, not faked


def test_openvino_runs_the_export_like_onnxruntime(onnx_exports: OnnxExports) -> None:
    pytest.importorskip("openvino")
    from model.backends import ExportedPredictor, RuntimeConfig
    from tests.service.helpers import random_pair

    path = str(onnx_exports.path("random64"))
    left, right = random_pair(96, 160, seed=5)
    ort_out = ExportedPredictor(RuntimeConfig("onnxruntime", path, num_threads=2)).predict(left, right)
    ov = ExportedPredictor(RuntimeConfig("openvino", path, num_threads=2))
    ov_out = ov.predict(left, right)
    assert ov_out.disparity.shape == (96, 160) and ov_out.disparity.dtype == np.float32
    diff = np.abs(ov_out.disparity - ort_out.disparity)
    assert diff.mean() <= 0.05 and (diff > 1).mean() <= 0.01, (diff.mean(), (diff > 1).mean())
    batch = ov.predict_batch([left, left[:90, :150]], [right, right[:90, :150]])  # one padded shape
    assert np.abs(batch[0].disparity - ov_out.disparity).mean() <= 0.05
    assert batch[1].disparity.shape == (90, 150)
    bf16 = ExportedPredictor(RuntimeConfig("openvino", path, num_threads=2, precision="bf16")).predict(left, right)
    assert np.isfinite(bf16.disparity).all() and bf16.disparity.shape == (96, 160)


def test_openvino_fp32_on_the_authors_fixture(shared_dir: Path, fixture_net: CFNet, onnx_exports: OnnxExports) -> None:
    """OpenVINO fp32 on the fixture: what every CPU reaches (FIXTURE_EVERY_CPU; the tier is logged:
    OpenVINO's 1/8 stage gave 5.2e-3 px on p128x320 against the tier's 5e-3, docs/export.md). bf16 is
    far off (most pixels > 0.5 px): it is offered on request, never by default."""
    pytest.importorskip("openvino")
    from model.backends import ExportedPredictor, RuntimeConfig

    tools = _fixture_tools(shared_dir)
    ov = ExportedPredictor(RuntimeConfig("openvino", str(onnx_exports.path("fixture")), num_threads=2))

    def infer(_: CFNet, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, ...]:
        outs = ov.run_padded(left.numpy(), right.numpy())
        return tuple(torch.from_numpy(outs[n]) for n in ("disparity", "disparity_s3", "disparity_s4"))

    report = tools.check_against_fixture(fixture_net, infer, str(shared_dir / "public_fixture.npz"), fill=False)
    for case, stats in report["cases"].items():
        log.info("OpenVINO fp32 vs the authors' outputs, %s: %s", case, stats)
    failures = fixture_failures(report, "OpenVINO fp32")
    assert not failures, failures


# ----------------------------------------------------------------------------- the backends' numpy side


def test_numpy_preprocessing_has_the_bits_of_model_preprocess() -> None:
    from cfnet_geometry import crop
    from model import pipeline
    from model.predictor import CFNET_INPUT
    from model.preprocess import IMAGENET_MEAN, IMAGENET_STD, crop_top_right, pad_top_right, to_normalized_tensor

    rng = np.random.default_rng(0)
    for shape in [(2, 70, 130, 3), (1, 64, 96, 1)]:
        images = rng.integers(0, 256, shape, dtype=np.uint8)
        ref = to_normalized_tensor(images if shape[-1] == 3 else images[..., 0])
        got = pipeline.normalize(images, IMAGENET_MEAN, IMAGENET_STD)
        assert got.dtype == np.float32 and np.array_equal(got, ref.numpy())
        padded, pads = pipeline.padded_batch([images], CFNET_INPUT)
        ref_padded, ref_pad = pad_top_right(ref)
        assert pads == [ref_pad] * shape[0] and np.array_equal(padded, ref_padded.numpy())
        assert np.array_equal(crop(padded, pads[0]), crop_top_right(ref_padded, ref_pad).numpy())


def test_exported_predictor_contract_and_errors(onnx_exports: OnnxExports) -> None:
    from model.backends import BackendInputError, ExportedPredictor, ModelFileError, RuntimeConfig
    from model.predictor import Predictor, PredictorConfig
    from tests.service.helpers import random_pair

    runtime = ExportedPredictor(RuntimeConfig("onnxruntime", str(onnx_exports.path("random64")), num_threads=1))
    assert (runtime.weights_id, runtime.random_weights, runtime.max_disparity) == ("random-seed0", True, 64)
    left, right = random_pair(70, 130, seed=2)
    out = runtime.predict(left, right)
    assert out.disparity.shape == (70, 130) and (out.uncertainty >= 0).all()
    torch_out = Predictor(PredictorConfig(max_disparity=64, allow_random_weights=True, seed=0, num_threads=1)).predict(
        left, right
    )
    diff = np.abs(out.disparity - torch_out.disparity)  # random weights: a few integer planes may flip
    assert diff.mean() <= 0.05 and (diff > 1).mean() <= 0.01, (diff.mean(), (diff > 1).mean())
    gray = runtime.predict(left[..., 0], right[..., 0])
    rgb = runtime.predict(np.repeat(left[..., :1], 3, -1), np.repeat(right[..., :1], 3, -1))
    assert np.array_equal(gray.disparity, rgb.disparity)
    with pytest.raises(BackendInputError, match="at least 64"):
        runtime.predict(left[:63], right[:63])
    with pytest.raises(BackendInputError, match="uint8"):
        runtime.predict(left.astype(np.float32), right.astype(np.float32))
    with pytest.raises(BackendInputError, match="padded shape"):
        runtime.predict_batch([left, left[:, :100]], [right, right[:, :100]])
    with pytest.raises(BackendInputError, match="up to 2048"):
        runtime.predict(np.zeros((64, 2080, 3), np.uint8), np.zeros((64, 2080, 3), np.uint8))
    with pytest.raises(ModelFileError, match="does not exist"):
        ExportedPredictor(RuntimeConfig("onnxruntime", "/nonexistent.onnx"))
    with pytest.raises(ValueError, match="openvino"):
        RuntimeConfig("onnxruntime", "x.onnx", precision="bf16")


def test_a_file_without_cfnet_metadata_is_refused(tmp_path: Path) -> None:
    import onnx
    from onnx import TensorProto, helper

    from model.backends import ExportedPredictor, ModelFileError, RuntimeConfig

    x = helper.make_tensor_value_info("left", TensorProto.FLOAT, [1, 3, 64, 64])
    y = helper.make_tensor_value_info("disparity", TensorProto.FLOAT, [1, 3, 64, 64])
    path = tmp_path / "other.onnx"
    onnx.save_model(
        helper.make_model(helper.make_graph([helper.make_node("Identity", ["left"], ["disparity"])], "g", [x], [y])),
        str(path),
    )
    with pytest.raises(ModelFileError, match="lacks CFNet metadata"):
        ExportedPredictor(RuntimeConfig("onnxruntime", str(path)))
    path.write_bytes(b"not onnx")
    with pytest.raises(ModelFileError, match="not a readable ONNX file"):
        ExportedPredictor(RuntimeConfig("onnxruntime", str(path)))


# ----------------------------------------------------------------------------- Triton and TensorRT


def test_triton_repository_parses_with_tritons_model_config(onnx_exports: OnnxExports, tmp_path: Path) -> None:
    """config.pbtxt through Triton's own schema (tritonclient's model_config_pb2, strict text format),
    then field by field."""
    from google.protobuf import text_format

    from model.export.__main__ import main

    model_config_pb2 = pytest.importorskip("tritonclient.grpc.model_config_pb2")
    onnx_path = onnx_exports.path("random64")
    assert (
        main(
            [
                "triton",
                "--onnx",
                str(onnx_path),
                "--repo",
                str(tmp_path),
                "--max-batch-size",
                "4",
                "--preferred-batch-size",
                "2",
                "--preferred-batch-size",
                "4",
            ]
        )
        == 0
    )
    model_dir = tmp_path / "cfnet"
    assert (model_dir / "1" / "model.onnx").read_bytes() == onnx_path.read_bytes()
    cfg = text_format.Parse((model_dir / "config.pbtxt").read_text(), model_config_pb2.ModelConfig())
    assert cfg.name == "cfnet" and cfg.platform == "onnxruntime_onnx" and cfg.max_batch_size == 4
    assert [i.name for i in cfg.input] == ["left", "right"]
    assert [o.name for o in cfg.output] == ["disparity", "uncertainty"]
    for i in cfg.input:
        assert i.data_type == model_config_pb2.TYPE_FP32 and list(i.dims) == [3, -1, -1]
        assert i.format == model_config_pb2.ModelInput.FORMAT_NCHW
    assert all(list(o.dims) == [-1, -1] and o.data_type == model_config_pb2.TYPE_FP32 for o in cfg.output)
    assert cfg.WhichOneof("scheduling_choice") == "dynamic_batching"
    assert list(cfg.dynamic_batching.preferred_batch_size) == [2, 4]
    assert cfg.dynamic_batching.max_queue_delay_microseconds == 10_000
    assert cfg.instance_group[0].kind == model_config_pb2.ModelInstanceGroup.KIND_GPU
    assert cfg.parameters["cfnet.weights_id"].string_value == "random-seed0"
    assert cfg.parameters["cfnet.max_disparity"].string_value == "64"
    from model.export.triton import TritonConfig, write_model_repository

    with pytest.raises(ValueError, match="engine file"):
        write_model_repository(onnx_path, tmp_path, TritonConfig(name="trt", platform="tensorrt_plan"))
    with pytest.raises(ValueError, match="exceeds the export's max batch"):
        write_model_repository(onnx_path, tmp_path, TritonConfig(max_batch_size=16))
    plan = tmp_path / "engine.plan"
    plan.write_bytes(b"engine bytes")
    trt_dir = write_model_repository(onnx_path, tmp_path, TritonConfig(name="trt", platform="tensorrt_plan"), plan)
    trt_cfg = text_format.Parse((trt_dir / "config.pbtxt").read_text(), model_config_pb2.ModelConfig())
    assert trt_cfg.platform == "tensorrt_plan" and (trt_dir / "1" / "model.plan").read_bytes() == b"engine bytes"


def test_tensorrt_profiles_and_trtexec_command(capsys: pytest.CaptureFixture[str]) -> None:
    from model.export.__main__ import main
    from model.export.tensorrt import parse_shapes, profiles_for, trtexec_command

    assert parse_shapes("375x1242, 256x512") == [(384, 1248), (256, 512)]  # the service's padded buckets
    with pytest.raises(ValueError, match="HxW"):
        parse_shapes("384-1248")
    profiles = profiles_for([(384, 1248)], max_batch=4, opt_batch=2, dynamic_profile=(256, 512))
    assert profiles[0].min == (1, 3, 384, 1248) and profiles[0].opt == (2, 3, 384, 1248)
    assert profiles[0].max == (4, 3, 384, 1248)
    assert profiles[1].min == (1, 3, 64, 64) and profiles[1].max == (4, 3, 1248, 1248)
    cmd = trtexec_command("m.onnx", "m.plan", "bf16", profiles[0])
    assert "--bf16" in cmd and "--optShapes=left:2x3x384x1248,right:2x3x384x1248" in cmd
    assert (
        main(
            [
                "tensorrt",
                "--onnx",
                "m.onnx",
                "--out",
                "m.plan",
                "--precision",
                "fp16",
                "--shapes",
                "375x1242,256x512",
                "--print-trtexec",
            ]
        )
        == 0
    )
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2 and all(line.startswith("trtexec --onnx=m.onnx") and "--fp16" in line for line in lines)
    assert "--saveEngine=m.p1.plan" in lines[1] and "left:1x3x256x512" in lines[1]


@pytest.mark.gpu
def test_tensorrt_engine_builds_and_matches_onnxruntime(onnx_exports: OnnxExports, tmp_path: Path) -> None:
    """On a CUDA host with the tensorrt package (bench/gpu_trt.sh times it)."""
    trt = pytest.importorskip("tensorrt")
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    from model.export.tensorrt import build_engine, profiles_for

    summary = build_engine(onnx_exports.path("random64"), tmp_path / "e.plan", "fp16", profiles_for([(96, 160)]))
    assert summary["half_precision_layers"] > 0 and (tmp_path / "e.plan").stat().st_size > 0, trt.__version__
