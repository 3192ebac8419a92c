"""Conversions between ROS messages and numpy arrays, with validation of everything a message claims.

No node here: these functions take and return message objects (rclpy message classes, or any object
with the same fields, e.g. what ``rosbags`` deserialises) and numpy arrays. Every check raises a
``ValueError`` subclass with a message that says which field is wrong and by how much, so a node can
log it and put it on its status topic without crashing.

Conventions
- Images in the stack are ``np.uint8`` arrays ``[H, W, 3]`` in RGB order.
- ``sensor_msgs/Image``: accepted encodings ``rgb8``, ``bgr8``, ``mono8`` (mono is expanded to 3
  channels). ``step`` may include row padding (``step >= width * channels``), ``len(data)`` must be
  exactly ``step * height``.
- ``sensor_msgs/CompressedImage``: ``format`` must name jpeg or png (``"jpeg"``, ``"png"``, or the
  image_transport form ``"bgr8; jpeg compressed bgr8"``); the image size is read from the jpeg/png
  header and bounded *before* decoding, and checked again after.
- ``std_msgs/UInt8MultiArray``: ``layout.dim`` is filled in the standard way (``label``, ``size``,
  ``stride`` with ``dim[i].stride = prod(size[i:])``), ``data_offset = 0``.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from vivla_ros.core.image_decoding import (  # noqa: F401 - re-exported: the decoders live in the core
    IMAGE_ENCODINGS,
    MAX_COMPRESSED_BYTES,
    MAX_IMAGE_SIDE,
    ImageValidationError,
    _as_uint8,
    _check_side,
    compressed_format_kind,
    compressed_image_size,
    compressed_msg_to_array,
    image_msg_to_array,
)

#: default bound on the payload of a multi-array (bytes)
MAX_MULTIARRAY_BYTES: int = 1 << 30


class MultiArrayValidationError(ValueError):
    """A multi-array whose layout does not match its data or the expected labels."""


# ------------------------------------------------------------------------------------------ stamps
def stamp_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time (or anything with ``sec``/``nanosec``), int ns, or float s -> int ns."""
    if stamp is None:
        return 0
    if hasattr(stamp, "sec") and hasattr(stamp, "nanosec"):
        return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    if isinstance(stamp, (int, np.integer)):
        return int(stamp)
    if isinstance(stamp, (float, np.floating)):
        return int(round(float(stamp) * 1e9))
    raise TypeError(f"cannot read a time stamp from {type(stamp).__name__}")


def ns_to_stamp(ns: int):
    """int ns -> builtin_interfaces/Time (negative values are clamped to 0)."""
    from builtin_interfaces.msg import Time

    ns = max(0, int(ns))
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def array_to_image_msg(arr: np.ndarray, encoding: str = "rgb8", stamp: Any = None, frame_id: str = ""):
    """uint8 [H, W, 3] RGB (or [H, W] grey) -> sensor_msgs/Image in ``encoding``.

    ``image_msg_to_array(array_to_image_msg(rgb, enc))`` gives ``rgb`` back exactly for rgb8/bgr8.
    ``stamp``: builtin_interfaces/Time, int ns or float s.
    """
    from sensor_msgs.msg import Image

    if encoding not in IMAGE_ENCODINGS:
        raise ValueError(f"encoding={encoding!r} is not one of {tuple(IMAGE_ENCODINGS)}")
    arr = np.asarray(arr)
    if arr.dtype != np.uint8:
        raise ValueError(f"array dtype {arr.dtype} is not uint8")
    if arr.ndim == 2:
        grey = arr
        rgb = np.repeat(arr[:, :, None], 3, axis=2)
    elif arr.ndim == 3 and arr.shape[2] == 3:
        rgb = arr
        grey = None
    else:
        raise ValueError(f"array shape {arr.shape} is not [H, W, 3] or [H, W]")
    if encoding == "rgb8":
        out = rgb
    elif encoding == "bgr8":
        out = rgb[:, :, ::-1]
    else:
        if grey is None:  # ITU-R BT.601 luma
            grey = np.clip(rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32) + 0.5, 0, 255)
            grey = grey.astype(np.uint8)
        out = grey
    out = np.ascontiguousarray(out)
    msg = Image()
    if stamp is not None:
        msg.header.stamp = stamp if hasattr(stamp, "nanosec") else ns_to_stamp(stamp_to_ns(stamp))
    msg.header.frame_id = frame_id
    msg.height, msg.width = int(out.shape[0]), int(out.shape[1])
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = int(out.shape[1] * IMAGE_ENCODINGS[encoding])
    msg.data = out.tobytes()
    return msg


# ------------------------------------------------------------------------------------------ compressed
def array_to_compressed_msg(
    arr: np.ndarray, fmt: str = "jpeg", stamp: Any = None, frame_id: str = "", jpeg_quality: int = 95
):
    """uint8 [H, W, 3] RGB -> sensor_msgs/CompressedImage (``fmt`` 'jpeg' or 'png')."""
    import cv2
    from sensor_msgs.msg import CompressedImage

    kind = compressed_format_kind(fmt)
    arr = np.asarray(arr)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"array {arr.dtype} {arr.shape} is not uint8 [H, W, 3]")
    bgr = np.ascontiguousarray(arr[:, :, ::-1])
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if kind == "jpeg" else []
    ok, buf = cv2.imencode(".jpg" if kind == "jpeg" else ".png", bgr, params)
    if not ok:
        raise ValueError(f"{kind} encoding failed")
    msg = CompressedImage()
    if stamp is not None:
        msg.header.stamp = stamp if hasattr(stamp, "nanosec") else ns_to_stamp(stamp_to_ns(stamp))
    msg.header.frame_id = frame_id
    msg.format = kind
    msg.data = buf.tobytes()
    return msg


# ------------------------------------------------------------------------------------------ multi-arrays
def fill_layout(layout: Any, shape: Sequence[int], labels: Sequence[str]) -> None:
    """Fill a std_msgs/MultiArrayLayout for a C-contiguous array of ``shape``."""
    from std_msgs.msg import MultiArrayDimension

    if len(labels) != len(shape):
        raise ValueError(f"{len(labels)} labels {list(labels)} for a {len(shape)}-d shape {tuple(shape)}")
    dims = []
    stride = int(np.prod(shape, dtype=np.int64)) if len(shape) else 0
    for label, size in zip(labels, shape):
        dims.append(MultiArrayDimension(label=str(label), size=int(size), stride=int(stride)))
        stride = stride // int(size) if size else 0
    layout.dim = dims
    layout.data_offset = 0


def array_to_multiarray(arr: np.ndarray, labels: Sequence[str] | None = None):
    """uint8 array -> std_msgs/UInt8MultiArray with ``layout.dim`` (label, size, stride) filled.

    ``labels`` default to ``dim0, dim1, ...``.
    """
    from std_msgs.msg import UInt8MultiArray

    arr = np.asarray(arr)
    if arr.dtype != np.uint8:
        raise ValueError(f"array dtype {arr.dtype} is not uint8")
    labels = list(labels) if labels is not None else [f"dim{i}" for i in range(arr.ndim)]
    msg = UInt8MultiArray()
    fill_layout(msg.layout, arr.shape, labels)
    msg.data = np.ascontiguousarray(arr).tobytes()
    return msg


def multiarray_to_array(
    msg: Any,
    expected_labels: Sequence[str] | None = None,
    *,
    max_bytes: int = MAX_MULTIARRAY_BYTES,
    dtype: Any = np.uint8,
) -> np.ndarray:
    """A std_msgs multi-array -> numpy array of the layout's shape (a copy). Raises MultiArrayValidationError.

    Checks: labels (when ``expected_labels`` is given), sizes >= 0, strides consistent with a
    C-contiguous layout, ``data_offset + prod(sizes) == len(data)``, and a bound on bytes.
    """
    dims = list(msg.layout.dim)
    if not dims:
        raise MultiArrayValidationError("layout.dim is empty")
    labels = [str(d.label) for d in dims]
    if expected_labels is not None and labels != list(expected_labels):
        raise MultiArrayValidationError(f"layout labels {labels} != expected {list(expected_labels)}")
    shape = [int(d.size) for d in dims]
    if any(s < 0 for s in shape):
        raise MultiArrayValidationError(f"negative size in layout {shape}")
    total = int(np.prod(shape, dtype=object))
    itemsize = np.dtype(dtype).itemsize
    if total * itemsize > max_bytes:
        raise MultiArrayValidationError(f"multi-array of shape {shape} is {total * itemsize} bytes > max {max_bytes}")
    expect = total
    for d, size in zip(dims, shape):
        if total and int(d.stride) != expect:
            raise MultiArrayValidationError(
                f"stride of dim {d.label!r} is {int(d.stride)}, expected {expect} for shape {shape}"
            )
        expect = expect // size if size else 0
    offset = int(msg.layout.data_offset)
    if isinstance(msg.data, np.ndarray):
        data = msg.data.reshape(-1).astype(dtype, copy=False)
    elif np.dtype(dtype) == np.uint8:
        data = _as_uint8(msg.data)
    else:
        data = np.asarray(msg.data, dtype=dtype)
    if offset < 0 or offset + total != data.size:
        raise MultiArrayValidationError(
            f"data size mismatch: len(data)={data.size} != data_offset+prod(sizes)={offset}+{total}"
        )
    return data[offset:].reshape(shape).copy()


# ------------------------------------------------------------------------------------------ processed demo
def processed_demo_to_multiarray(demo: Any):
    """ProcessedDemo -> std_msgs/UInt8MultiArray [frame, height, width, channel=4] (RGB + flow mask).

    An empty array (frame size 0) means "no demo" (what the ingest node publishes on ``clear``).
    """
    from vivla_ros.core.demo_processing import PROCESSED_LABELS

    return array_to_multiarray(demo.to_array4(), PROCESSED_LABELS)


def empty_processed_multiarray(height: int = 128, width: int = 128):
    """The "no demo" message: shape [0, height, width, 4]."""
    from vivla_ros.core.demo_processing import PROCESSED_LABELS

    return array_to_multiarray(np.zeros((0, int(height), int(width), 4), np.uint8), PROCESSED_LABELS)


def multiarray_to_processed_demo(msg: Any, fps: float = 10.0, *, max_bytes: int = MAX_MULTIARRAY_BYTES):
    """/demo/processed message -> ProcessedDemo, or None for the empty "no demo" message.

    ``fps`` is not carried by the message (it is in the ``published`` status JSON; default 10 Hz).
    ``demo_id`` is recomputed from the content, so it equals the one in the status message.
    Raises MultiArrayValidationError on a bad layout.
    """
    from vivla_ros.core.demo_processing import PROCESSED_LABELS, ProcessedDemo

    arr = multiarray_to_array(msg, PROCESSED_LABELS, max_bytes=max_bytes)
    if arr.shape[3] != 4:
        raise MultiArrayValidationError(f"processed demo has {arr.shape[3]} channels, expected 4 (RGB + mask)")
    if arr.shape[0] == 0:
        return None
    return ProcessedDemo.from_array4(arr, fps=fps, source="msg")


def markers_to_msg(specs: list[dict], stamp=None, frame_id: str = "panda_link0"):
    """``vivla_ros.core.scene_perception.marker_specs`` -> visualization_msgs/MarkerArray (a DELETEALL first, so
    objects that left the view disappear in RViz)."""
    from visualization_msgs.msg import Marker, MarkerArray

    types = {"cube": Marker.CUBE, "cylinder": Marker.CYLINDER, "sphere": Marker.SPHERE, "text": Marker.TEXT_VIEW_FACING}
    arr = MarkerArray()
    clear = Marker()
    clear.action = Marker.DELETEALL
    clear.header.frame_id = frame_id
    arr.markers.append(clear)
    for sp in specs:
        m = Marker()
        m.header.frame_id = frame_id
        if stamp is not None:
            m.header.stamp = stamp
        m.ns, m.id, m.type, m.action = sp["ns"], int(sp["id"]), types[sp["type"]], Marker.ADD
        m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(v) for v in sp["position"])
        m.pose.orientation.w = 1.0
        m.scale.x, m.scale.y, m.scale.z = (float(v) for v in sp["scale"])
        m.color.r, m.color.g, m.color.b, m.color.a = (float(v) for v in sp["rgba"])
        m.text = sp.get("text", "")
        arr.markers.append(m)
    return arr
