"""Unit tests of the torch-free pieces: upload decoding, options, settings, the batch queue, shm layout."""

from __future__ import annotations

import asyncio
import io
import struct
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from pydantic import ValidationError

from cfnet_geometry import padded_shape
from service import uploads
from service.batching import QueuedRequest, ShapeBatchQueue
from service.errors import (
    BadImageError,
    DeadlineExceededError,
    ImageSizeMismatchError,
    ImageTooSmallError,
    InvalidParameterError,
    OverloadedError,
    PayloadTooLargeError,
    UnsupportedFormatError,
)
from service.options import InferenceOptions, depth_from_disparity, resolve_deadline, validity_mask
from service.settings import Settings, load_settings
from service.workers.shm import BatchLayout, ShmSlot, image_view, map_view
from tests.service.helpers import encode, random_pair


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_header_only(width: int, height: int, bit_depth: int = 8, color_type: int = 0) -> bytes:
    """A PNG that declares ``width`` x ``height`` but carries a tiny IDAT (a decompression bomb)."""
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, color_type, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _png_chunk(b"IHDR", ihdr)
        + _png_chunk(b"IDAT", zlib.compress(b"\x00" * 1024))
        + _png_chunk(b"IEND", b"")
    )


# ----------------------------------------------------------------------------- upload decoding


@pytest.mark.parametrize("fmt", ["PNG", "PPM"])
def test_lossless_formats_round_trip(fmt: str) -> None:
    left, _ = random_pair(70, 90, seed=1)
    out = uploads.decode_image(encode(left, fmt), "left", 10**6)
    assert out.dtype == np.uint8 and out.shape == (70, 90, 3)
    np.testing.assert_array_equal(out, left)


def test_jpeg_decodes_like_pillow() -> None:
    left, _ = random_pair(64, 96, seed=2)
    jpeg = encode(left, "JPEG", quality=95)
    out = uploads.decode_image(jpeg, "left", 10**6)
    assert out.shape == (64, 96, 3)
    np.testing.assert_array_equal(out, np.asarray(Image.open(io.BytesIO(jpeg)).convert("RGB")))


def test_gray_8_and_16_bit_become_replicated_rgb() -> None:
    gray = np.arange(64 * 80, dtype=np.uint32).reshape(64, 80) % 256
    out8 = uploads.decode_image(encode(gray.astype(np.uint8), "PNG"), "left", 10**6)
    assert out8.shape == (64, 80, 3)
    for c in range(3):
        np.testing.assert_array_equal(out8[..., c], gray)
    wide = (gray * 257).astype(np.uint16)  # 16-bit gray PNG; the high byte is the 8-bit value
    out16 = uploads.decode_image(encode(wide, "PNG"), "left", 10**6)
    np.testing.assert_array_equal(out16[..., 1], gray)
    pgm16 = b"P5\n80 64\n65535\n" + wide.astype(">u2").tobytes()
    np.testing.assert_array_equal(uploads.decode_image(pgm16, "left", 10**6)[..., 2], gray)


def test_decode_errors() -> None:
    left, right = random_pair(64, 128, seed=3)
    png = encode(left)
    with pytest.raises(BadImageError, match="not an image"):
        uploads.decode_pair(b"hello world", png, 10**6)
    with pytest.raises(BadImageError, match="truncated"):
        uploads.decode_pair(png[: len(png) // 2], png, 10**6)
    with pytest.raises(ImageSizeMismatchError, match=r"128x64.*160x64"):
        uploads.decode_pair(png, encode(random_pair(64, 160, seed=3)[1]), 10**6)
    with pytest.raises(ImageTooSmallError, match="smaller than 64"):
        uploads.decode_pair(encode(left[:32]), encode(right[:32]), 10**6)
    gif = io.BytesIO()
    Image.fromarray(left).save(gif, format="GIF")
    with pytest.raises(UnsupportedFormatError, match="GIF"):
        uploads.decode_pair(gif.getvalue(), png, 10**6)
    with pytest.raises(PayloadTooLargeError, match="exceeds the limit of 5000"):
        uploads.decode_pair(png, png, 5000)


def test_bomb_is_refused_from_the_header() -> None:
    t0 = time.perf_counter()
    for side, match in [(10000, "10000x10000 = 100000000 pixels exceeds"), (60000, "exceeds limit")]:
        bomb = png_header_only(side, side)
        assert len(bomb) < 200
        with pytest.raises(PayloadTooLargeError, match=match):
            uploads.decode_pair(bomb, bomb, 4_000_000)
    assert time.perf_counter() - t0 < 0.5


# ----------------------------------------------------------------------------- options


def test_options_validation() -> None:
    assert InferenceOptions.create().wants_depth is False
    assert InferenceOptions.create(700.0, 0.5, 2.0).wants_depth
    for kwargs, match in [
        ({"focal_px": 700.0}, "go together"),
        ({"focal_px": -1.0, "baseline_m": 0.5}, "focal_px must be > 0"),
        ({"focal_px": 700.0, "baseline_m": float("nan")}, "finite"),
        ({"max_uncertainty": -0.1}, ">= 0"),
        ({"max_uncertainty": float("inf")}, "finite"),
    ]:
        with pytest.raises(InvalidParameterError, match=match):
            InferenceOptions.create(**kwargs)  # type: ignore[arg-type]


def test_deadline() -> None:
    s = Settings(allow_random_weights=True, default_timeout_s=5, max_timeout_s=10)
    assert resolve_deadline(None, s, now=100.0) == 105.0
    assert resolve_deadline(2.5, s, now=100.0) == 102.5
    for bad in (0.0, -1.0, float("nan"), 11.0):
        with pytest.raises(InvalidParameterError, match="timeout_s"):
            resolve_deadline(bad, s, now=0.0)


def test_depth_and_mask() -> None:
    d = np.array([[2.0, 0.0, -1.0, 4.0]], dtype=np.float32)
    u = np.array([[0.5, 0.5, 0.5, 3.0]], dtype=np.float32)
    np.testing.assert_allclose(depth_from_disparity(d, 100.0, 0.5), [[25.0, 0.0, 0.0, 12.5]])
    valid = validity_mask(u, 1.0)
    np.testing.assert_array_equal(valid, [[True, True, True, False]])
    np.testing.assert_allclose(depth_from_disparity(d, 100.0, 0.5, valid), [[25.0, 0.0, 0.0, 0.0]])


# ----------------------------------------------------------------------------- settings


def test_settings_env_and_flags(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CFNET_HTTP_PORT", "9001")
    monkeypatch.setenv("CFNET_DEVICES", "cuda:0,cuda:1")
    monkeypatch.setenv("CFNET_ALLOW_RANDOM_WEIGHTS", "true")
    s = load_settings(["--max-batch-size", "8", "--http-port", "9002", "--log-format", "json"])
    assert (s.http_port, s.devices, s.max_batch_size, s.log_format) == (9002, ["cuda:0", "cuda:1"], 8, "json")
    assert s.threads_per_worker() >= 1


def test_settings_refuse_bad_values(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CFNET_ALLOW_RANDOM_WEIGHTS", raising=False)
    with pytest.raises(ValidationError, match="allow-random-weights"):
        Settings(checkpoint=None)
    for kwargs, match in [
        ({"max_disparity": 100}, "multiple of 32"),
        ({"devices": "tpu"}, "not cpu"),
        ({"precision": "fp16"}, "needs CUDA"),
        ({"default_timeout_s": 50, "max_timeout_s": 10}, "exceeds"),
        ({"checkpoint": "/nonexistent.ckpt"}, "not a file"),
    ]:
        with pytest.raises(ValidationError, match=match):
            Settings(allow_random_weights=True, **kwargs)  # type: ignore[arg-type]


def test_shipped_checkpoint_is_the_default_unless_random_is_asked(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import service.settings as settings_module

    monkeypatch.delenv("CFNET_ALLOW_RANDOM_WEIGHTS", raising=False)
    monkeypatch.delenv("CFNET_CHECKPOINT", raising=False)
    shipped = tmp_path / "cfnet_synthetic.fp16.pt"
    monkeypatch.setattr(settings_module, "SHIPPED_CHECKPOINT", shipped)
    with pytest.raises(ValidationError, match="allow-random-weights"):
        load_settings([])  # nothing shipped, nothing asked: refuse to guess
    shipped.write_bytes(b"weights")
    assert load_settings([]).checkpoint == shipped
    assert load_settings(["--allow-random-weights"]).checkpoint is None
    other = tmp_path / "mine.ckpt"
    other.write_bytes(b"weights")
    assert load_settings(["--allow-random-weights", "--checkpoint", str(other)]).checkpoint == other
    assert load_settings([]).max_disparity is None  # resolved from the checkpoint by the worker


def test_padded_shape() -> None:
    assert padded_shape(64, 128) == (64, 128)
    assert padded_shape(65, 97) == (96, 128)
    assert padded_shape(375, 1242) == (384, 1248)


# ----------------------------------------------------------------------------- batch queue


def _req(loop: asyncio.AbstractEventLoop, h: int, w: int, deadline: float = 1e18) -> QueuedRequest:
    img = np.zeros((h, w, 3), np.uint8)
    return QueuedRequest(left=img, right=img, deadline=deadline, future=loop.create_future())


def test_queue_batches_by_shape_and_window() -> None:
    async def run() -> None:
        loop = asyncio.get_running_loop()
        q = ShapeBatchQueue(capacity=10, max_batch_size=3, max_wait_s=0.2)
        a = [_req(loop, 64, 128) for _ in range(4)]
        b = [_req(loop, 96, 128) for _ in range(2)]
        for r in (a[0], b[0], a[1], a[2], b[1], a[3]):
            q.put(r)
        t0 = time.monotonic()
        first = await q.get_batch()  # bucket a is full: no waiting
        assert first == a[:3] and time.monotonic() - t0 < 0.05
        second = await q.get_batch()  # b (oldest head) after its window
        assert second == b and time.monotonic() - t0 >= 0.15
        third = await q.get_batch()
        assert third == [a[3]] and len(q) == 0

    asyncio.run(run())


def test_queue_bounded_drops_cancelled_and_expired() -> None:
    async def run() -> None:
        loop = asyncio.get_running_loop()
        q = ShapeBatchQueue(capacity=3, max_batch_size=4, max_wait_s=0.0, retry_after_s=lambda: 7.0)
        keep, cancelled, expired = _req(loop, 64, 64), _req(loop, 64, 64), _req(loop, 64, 64, deadline=0.0)
        for r in (keep, cancelled, expired):
            q.put(r)
        with pytest.raises(OverloadedError) as info:
            q.put(_req(loop, 64, 64))
        assert info.value.retry_after_s == 7.0
        cancelled.future.cancel()
        assert await q.get_batch() == [keep]
        with pytest.raises(DeadlineExceededError):
            expired.future.result()
        assert len(q) == 0

    asyncio.run(run())


def test_queue_flush_skips_the_window() -> None:
    async def run() -> None:
        loop = asyncio.get_running_loop()
        q = ShapeBatchQueue(capacity=3, max_batch_size=4, max_wait_s=60.0)
        r = _req(loop, 64, 64)
        q.put(r)
        assert q.pop_ready() is None
        q.flush = True
        assert await asyncio.wait_for(q.get_batch(), 1.0) == [r]

    asyncio.run(run())


def test_shm_layout_round_trip() -> None:
    layout = BatchLayout.plan([(64, 128), (70, 90)])
    slot = ShmSlot("test")
    try:
        slot.ensure(layout.nbytes)
        left, right = random_pair(70, 90, seed=5)
        image_view(slot.buf, layout.pairs[1], "left")[...] = left
        image_view(slot.buf, layout.pairs[1], "right")[...] = right
        map_view(slot.buf, layout.pairs[0], "disparity")[...] = 1.5
        np.testing.assert_array_equal(image_view(slot.buf, layout.pairs[1], "left"), left)
        np.testing.assert_array_equal(image_view(slot.buf, layout.pairs[1], "right"), right)
        assert float(map_view(slot.buf, layout.pairs[0], "disparity").mean()) == 1.5
        name = slot.name
        slot.ensure(layout.nbytes * 10)  # grows into a new segment
        assert slot.name != name and slot.size >= layout.nbytes * 10
    finally:
        slot.close()
