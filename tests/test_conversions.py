"""Message <-> array conversions: round trips, and every kind of bad input refused with a clear reason."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("sensor_msgs")

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from sensor_msgs.msg import CompressedImage, Image  # noqa: E402
from std_msgs.msg import MultiArrayDimension, UInt8MultiArray  # noqa: E402

from vivla_ros.conversions import (
    ImageValidationError,
    MultiArrayValidationError,  # noqa: E402
    array_to_compressed_msg,
    array_to_image_msg,
    array_to_multiarray,
    compressed_msg_to_array,
    empty_processed_multiarray,
    image_msg_to_array,
    multiarray_to_array,
    multiarray_to_processed_demo,
    ns_to_stamp,
    processed_demo_to_multiarray,
    stamp_to_ns,
)
from vivla_ros.core.demo_processing import PROCESSED_LABELS, ProcessedDemo  # noqa: E402

RNG = np.random.default_rng(0)
RGB = RNG.integers(0, 256, size=(6, 5, 3), dtype=np.uint8)


def smooth(h=32, w=40):
    yy, xx = np.mgrid[0:h, 0:w]
    return np.stack([xx * 255 // w, yy * 255 // h, (xx + yy) * 255 // (h + w)], axis=2).astype(np.uint8)


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8"])
def test_raw_round_trip_exact(encoding):
    msg = array_to_image_msg(RGB, encoding, stamp=1.25, frame_id="cam")
    assert msg.width == 5 and msg.height == 6 and msg.step == 15 and msg.encoding == encoding
    assert stamp_to_ns(msg.header.stamp) == 1_250_000_000 and msg.header.frame_id == "cam"
    assert np.array_equal(image_msg_to_array(msg), RGB)
    if encoding == "bgr8":  # really BGR on the wire
        assert bytes(msg.data[:3]) == bytes(RGB[0, 0, ::-1])


def test_mono_and_padded_rows():
    grey = RNG.integers(0, 256, size=(4, 7), dtype=np.uint8)
    out = image_msg_to_array(array_to_image_msg(grey, "mono8"))
    assert out.shape == (4, 7, 3) and np.array_equal(out[..., 1], grey)
    # step with padding bytes at the end of every row
    padded = np.zeros((6, 5 * 3 + 4), np.uint8)
    padded[:, :15] = RGB.reshape(6, 15)
    msg = Image(encoding="rgb8", width=5, height=6, step=19, data=padded.tobytes())
    assert np.array_equal(image_msg_to_array(msg), RGB)


def _img(**kw):
    msg = array_to_image_msg(RGB, "rgb8")
    for k, v in kw.items():
        setattr(msg, k, v)
    return msg


@pytest.mark.parametrize(
    "kw, needle",
    [
        ({"encoding": "rgba8"}, "unsupported encoding 'rgba8'"),
        ({"encoding": "16UC1"}, "unsupported encoding '16UC1'"),
        ({"encoding": ""}, "unsupported encoding ''"),
        ({"width": 0}, "zero-size image: width=0"),
        ({"height": 0, "data": b""}, "zero-size image: height=0"),
        ({"step": 14}, "step mismatch: step=14 < width*channels"),
        ({"step": 18}, "step mismatch: step=18 but len(data)/height"),
        ({"height": 7}, "data size mismatch"),
        ({"width": 5000}, "image too large: width=5000 > max 4096"),
        ({"height": 100000}, "image too large: height=100000"),
        ({"data": b"\x00" * 10}, "data size mismatch: len(data)=10"),
    ],
)
def test_bad_raw_images_refused(kw, needle):
    with pytest.raises(ImageValidationError) as err:
        image_msg_to_array(_img(**kw))
    assert needle in str(err.value)
    assert isinstance(err.value, ValueError)


def test_size_bound_is_a_parameter():
    with pytest.raises(ImageValidationError, match="width=5 > max 4"):
        image_msg_to_array(_img(), max_width=4)


@settings(max_examples=150, deadline=None)
@given(
    width=st.integers(-3, 70),
    height=st.integers(-3, 70),
    step=st.integers(-3, 300),
    n=st.integers(0, 2000),
    encoding=st.sampled_from(["rgb8", "bgr8", "mono8", "yuv422", "8UC3"]),
)
def test_lying_headers_never_crash(width, height, step, n, encoding):
    """Whatever the header claims, the result is a valid image or an ImageValidationError."""
    msg = Image()
    msg.width, msg.height, msg.step, msg.encoding = max(width, 0), max(height, 0), max(step, 0), encoding
    msg.data = bytes(n)
    try:
        out = image_msg_to_array(msg)
    except ImageValidationError:
        return
    assert out.dtype == np.uint8 and out.shape == (msg.height, msg.width, 3)


@pytest.mark.parametrize("fmt", ["jpeg", "png", "bgr8; jpeg compressed bgr8", "rgb8; png compressed bgr8"])
def test_compressed_round_trip(fmt):
    img = smooth()
    msg = array_to_compressed_msg(img, fmt.split(";")[-1].split()[0] if ";" in fmt else fmt)
    msg.format = fmt
    out = compressed_msg_to_array(msg)
    assert out.shape == img.shape
    err = np.abs(out.astype(int) - img.astype(int)).mean()
    assert err == 0 if "png" in fmt else err < 3.0
    # the colour order is right (a red-only image stays red)
    red = np.zeros((16, 16, 3), np.uint8)
    red[..., 0] = 200
    back = compressed_msg_to_array(array_to_compressed_msg(red, "png" if "png" in fmt else "jpeg"))
    assert back[..., 0].mean() > 150 and back[..., 2].mean() < 30


def _png_with_header_size(w: int, h: int) -> bytes:
    import struct
    import zlib

    good = bytes(array_to_compressed_msg(smooth(8, 8), "png").data)
    ihdr = struct.pack(">II", w, h) + good[24:29]
    crc = struct.pack(">I", zlib.crc32(b"IHDR" + ihdr) & 0xFFFFFFFF)
    return good[:16] + ihdr + crc + good[33:]


@pytest.mark.parametrize(
    "fmt, data, needle",
    [
        ("jpeg", b"", "zero-size image: compressed data is empty"),
        ("jpeg", b"hello world, not an image", "not a JPEG stream"),
        ("png", b"\x89PNG garbage", "not a PNG stream"),
        ("jpeg", b"\xff\xd8\xff" + bytes(range(256)) * 3, "garbage compressed data"),
        ("jpeg", b"\xff\xd8\xff\xe0\x00\x10JFIF\x00" + b"\x00" * 300, "garbage compressed data"),
        ("tiff", b"II*\x00", "unsupported compressed format 'tiff'"),
        ("jpeg png", b"\xff\xd8\xff", "unsupported compressed format"),
        ("png", _png_with_header_size(100_000, 100_000), "image too large: width=100000"),
        ("png", _png_with_header_size(0, 8), "zero-size image: width=0"),
    ],
)
def test_bad_compressed_refused(fmt, data, needle):
    with pytest.raises(ImageValidationError) as err:
        compressed_msg_to_array(CompressedImage(format=fmt, data=data))
    assert needle in str(err.value)


def test_truncated_and_mislabelled_compressed_refused():
    jpeg = bytes(array_to_compressed_msg(smooth(), "jpeg").data)
    png = bytes(array_to_compressed_msg(smooth(), "png").data)
    with pytest.raises(ImageValidationError, match="not a PNG"):
        compressed_msg_to_array(CompressedImage(format="png", data=jpeg))
    with pytest.raises(ImageValidationError, match="could not be decoded|garbage"):
        compressed_msg_to_array(CompressedImage(format="png", data=png[:40]))
    with pytest.raises(ImageValidationError, match="compressed data too large"):
        compressed_msg_to_array(CompressedImage(format="jpeg", data=jpeg), max_bytes=100)


@settings(max_examples=100, deadline=None)
@given(
    data=st.binary(min_size=0, max_size=600),
    fmt=st.sampled_from(["jpeg", "png"]),
    prefix=st.sampled_from([b"", b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR"]),
)
def test_random_compressed_bytes_never_crash(data, fmt, prefix):
    try:
        out = compressed_msg_to_array(CompressedImage(format=fmt, data=prefix + data))
    except ImageValidationError:
        return
    assert out.dtype == np.uint8 and out.ndim == 3 and out.shape[2] == 3


def test_stamps():
    assert stamp_to_ns(ns_to_stamp(3_000_000_007)) == 3_000_000_007
    assert stamp_to_ns(2.5) == 2_500_000_000 and stamp_to_ns(7) == 7 and stamp_to_ns(None) == 0
    assert stamp_to_ns(ns_to_stamp(-5)) == 0


def test_multiarray_layout_and_round_trip():
    arr = RNG.integers(0, 256, size=(3, 4, 5, 4), dtype=np.uint8)
    msg = array_to_multiarray(arr, PROCESSED_LABELS)
    assert [(d.label, d.size, d.stride) for d in msg.layout.dim] == [
        ("frame", 3, 240),
        ("height", 4, 80),
        ("width", 5, 20),
        ("channel", 4, 4),
    ]
    assert msg.layout.data_offset == 0
    assert np.array_equal(multiarray_to_array(msg, PROCESSED_LABELS), arr)
    assert [d.label for d in array_to_multiarray(arr[0]).layout.dim] == ["dim0", "dim1", "dim2"]


def _bad_layout(mutate):
    msg = array_to_multiarray(np.zeros((2, 3, 4, 4), np.uint8), PROCESSED_LABELS)
    mutate(msg)
    return msg


@pytest.mark.parametrize(
    "mutate, needle",
    [
        (lambda m: setattr(m.layout.dim[0], "label", "time"), "layout labels"),
        (lambda m: setattr(m.layout.dim[1], "stride", 7), "stride of dim 'height' is 7"),
        (lambda m: setattr(m, "data", b"\x00" * 5), "data size mismatch"),
        (lambda m: setattr(m.layout.dim[0], "size", 1000000), "stride of dim 'frame' is 96, expected 48000000"),
        (lambda m: setattr(m.layout, "dim", []), "layout.dim is empty"),
        (lambda m: setattr(m.layout, "data_offset", 3), "data size mismatch"),
    ],
)
def test_bad_multiarray_refused(mutate, needle):
    with pytest.raises(MultiArrayValidationError) as err:
        multiarray_to_array(_bad_layout(mutate), PROCESSED_LABELS)
    assert needle in str(err.value)


def test_multiarray_byte_bound():
    msg = UInt8MultiArray()
    msg.layout.dim = [
        MultiArrayDimension(label="frame", size=1 << 20, stride=1 << 40),
        MultiArrayDimension(label="height", size=1 << 20, stride=1 << 20),
    ]
    with pytest.raises(MultiArrayValidationError, match="bytes > max"):
        multiarray_to_array(msg)


def test_processed_demo_message_round_trip():
    frames = RNG.integers(0, 256, size=(4, 8, 8, 3), dtype=np.uint8)
    mask = RNG.integers(0, 256, size=(4, 8, 8), dtype=np.uint8)
    demo = ProcessedDemo.from_array4(np.concatenate([frames, mask[..., None]], 3), fps=10.0)
    back = multiarray_to_processed_demo(processed_demo_to_multiarray(demo))
    assert back.demo_id == demo.demo_id
    assert np.array_equal(back.frames, frames) and np.array_equal(back.flow_mask, mask)
    assert multiarray_to_processed_demo(empty_processed_multiarray(8, 8)) is None
