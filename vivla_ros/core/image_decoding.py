"""Decoding of image messages into validated frames (ROS-free: duck-typed on the message's fields).

``image_msg_to_array`` (sensor_msgs/Image) and ``compressed_msg_to_array`` (sensor_msgs/CompressedImage) accept
rclpy messages and the ``rosbags`` ones alike, and raise ``ImageValidationError`` (saying why) for anything that
is not a sound frame within the bounds. ``vivla_ros.conversions`` re-exports them next to the encoders; the demo
processing core reads bags with them (which is why they live here, below both).
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np

#: encoding -> number of channels of the accepted raw image encodings
IMAGE_ENCODINGS: dict[str, int] = {"rgb8": 3, "bgr8": 3, "mono8": 1}
#: default bound on each side of an accepted image (pixels)
MAX_IMAGE_SIDE: int = 4096
#: default bound on the payload of a CompressedImage (bytes)
MAX_COMPRESSED_BYTES: int = 32 * 1024 * 1024
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_MAGIC = b"\xff\xd8\xff"


class ImageValidationError(ValueError):
    """An image message that cannot be turned into a frame (the message says why)."""


def _as_uint8(data: Any) -> np.ndarray:
    """The payload of a uint8[] field (array.array, bytes, list, numpy) as a flat uint8 view/copy."""
    if isinstance(data, np.ndarray):
        return data.reshape(-1).astype(np.uint8, copy=False)
    try:
        return np.frombuffer(memoryview(data).cast("B"), dtype=np.uint8)
    except TypeError:
        return np.asarray(list(data), dtype=np.uint8)


def _check_side(name: str, value: Any, max_side: int) -> int:
    if not isinstance(value, (int, np.integer)):
        raise ImageValidationError(f"{name}={value!r} is not an integer")
    value = int(value)
    if value <= 0:
        raise ImageValidationError(f"zero-size image: {name}={value}")
    if value > max_side:
        raise ImageValidationError(f"image too large: {name}={value} > max {max_side}")
    return value


# ------------------------------------------------------------------------------------------ raw images
def image_msg_to_array(msg: Any, *, max_width: int = MAX_IMAGE_SIDE, max_height: int = MAX_IMAGE_SIDE) -> np.ndarray:
    """sensor_msgs/Image -> uint8 [H, W, 3] RGB (a copy). Raises ImageValidationError."""
    encoding = str(getattr(msg, "encoding", ""))
    if encoding not in IMAGE_ENCODINGS:
        shown = encoding if len(encoding) <= 32 else encoding[:32] + "..."
        raise ImageValidationError(f"unsupported encoding {shown!r} (accepted: {', '.join(IMAGE_ENCODINGS)})")
    channels = IMAGE_ENCODINGS[encoding]
    width = _check_side("width", msg.width, max_width)
    height = _check_side("height", msg.height, max_height)
    step = msg.step
    if not isinstance(step, (int, np.integer)):
        raise ImageValidationError(f"step={step!r} is not an integer")
    step = int(step)
    row = width * channels
    if step < row:
        raise ImageValidationError(f"step mismatch: step={step} < width*channels={width}*{channels}={row}")
    if step > row + 4096:
        raise ImageValidationError(
            f"step mismatch: step={step} pads rows by more than 4096 bytes (width*channels={row})"
        )
    data = _as_uint8(msg.data)
    if data.size != step * height:
        if data.size % height == 0 and data.size // height >= row:
            raise ImageValidationError(
                f"step mismatch: step={step} but len(data)/height={data.size}/{height}={data.size // height}"
            )
        raise ImageValidationError(
            f"data size mismatch: len(data)={data.size} != step*height={step}*{height}={step * height}"
        )
    img = data.reshape(height, step)[:, :row].reshape(height, width, channels)
    if encoding == "rgb8":
        return np.ascontiguousarray(img)
    if encoding == "bgr8":
        return np.ascontiguousarray(img[:, :, ::-1])
    return np.ascontiguousarray(np.repeat(img, 3, axis=2))  # mono8


def compressed_format_kind(fmt: str) -> str:
    """'jpeg' or 'png' from a CompressedImage ``format`` string; raises ImageValidationError otherwise."""
    f = str(fmt).lower()
    has_jpeg = "jpeg" in f or "jpg" in f
    has_png = "png" in f
    if has_jpeg == has_png:
        shown = fmt if len(str(fmt)) <= 48 else str(fmt)[:48] + "..."
        raise ImageValidationError(f"unsupported compressed format {shown!r} (accepted: jpeg, png)")
    return "jpeg" if has_jpeg else "png"


def compressed_image_size(data: bytes, kind: str) -> tuple[int, int]:
    """(width, height) read from a jpeg/png header without decoding; raises ImageValidationError."""
    if kind == "png":
        if data[:8] != _PNG_MAGIC or len(data) < 24 or data[12:16] != b"IHDR":
            raise ImageValidationError("garbage compressed data: not a PNG stream (bad signature or IHDR)")
        w, h = struct.unpack(">II", data[16:24])
        return int(w), int(h)
    if data[:3] != _JPEG_MAGIC:
        raise ImageValidationError("garbage compressed data: not a JPEG stream (no SOI marker)")
    i, n = 2, len(data)
    while i + 4 <= n:  # walk the marker segments up to a start-of-frame
        if data[i] != 0xFF:
            raise ImageValidationError(f"garbage compressed data: broken JPEG marker at byte {i}")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        seg_len = struct.unpack(">H", data[i + 2 : i + 4])[0]
        if seg_len < 2:
            raise ImageValidationError("garbage compressed data: bad JPEG segment length")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if i + 9 > n:
                break
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            return int(w), int(h)
        if marker == 0xD9:
            break
        i += 2 + seg_len
    raise ImageValidationError("garbage compressed data: JPEG without a start-of-frame header")


def compressed_msg_to_array(
    msg: Any,
    *,
    max_width: int = MAX_IMAGE_SIDE,
    max_height: int = MAX_IMAGE_SIDE,
    max_bytes: int = MAX_COMPRESSED_BYTES,
) -> np.ndarray:
    """sensor_msgs/CompressedImage (jpeg/png) -> uint8 [H, W, 3] RGB. Raises ImageValidationError."""
    import cv2

    kind = compressed_format_kind(getattr(msg, "format", ""))
    data = _as_uint8(msg.data)
    if data.size == 0:
        raise ImageValidationError("zero-size image: compressed data is empty")
    if data.size > max_bytes:
        raise ImageValidationError(f"compressed data too large: {data.size} bytes > max {max_bytes}")
    raw = data.tobytes()
    w, h = compressed_image_size(raw, kind)
    _check_side("width", w, max_width)
    _check_side("height", h, max_height)
    img = cv2.imdecode(data, cv2.IMREAD_COLOR)  # BGR, 3 channels (grey is expanded)
    if img is None or img.ndim != 3 or img.shape[2] != 3:
        raise ImageValidationError(f"garbage compressed data: {kind} stream could not be decoded")
    if img.shape[0] != h or img.shape[1] != w:
        raise ImageValidationError(f"decoded size {img.shape[1]}x{img.shape[0]} differs from the header's {w}x{h}")
    return np.ascontiguousarray(img[:, :, ::-1])
