"""ROS-free demo processing: validation, bounded memory, resampling, file and bag loading."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from vivla_ros.core.demo_processing import (
    DemoAssembler,
    DemoConfig,
    DemoRefused,
    FileLimits,
    FrameRefused,
    IdentityPreprocessor,
    ProcessedDemo,
    RawDemo,
    check_demo_path,
    demo_hash,
    load_demo_file,
    process_demo,
    resample_indices,
)

MS = 1_000_000


def frame(i: int, h: int = 24, w: int = 32) -> np.ndarray:
    """A frame whose pixels encode its index (so resampling can be checked exactly)."""
    return np.full((h, w, 3), i % 256, np.uint8)


def feed(asm: DemoAssembler, n: int, period_ns: int = 100 * MS, t0: int = 0):
    for i in range(n):
        asm.add_frame(frame(i), t0 + i * period_ns)


def small(**kw) -> DemoConfig:
    return DemoConfig(height=16, width=16, **kw)


@pytest.mark.parametrize(
    "kw, needle",
    [
        ({"fps": 0.0}, "fps=0.0"),
        ({"fps": float("nan")}, "fps=nan"),
        ({"height": 3}, "height=3"),
        ({"width": 128.0}, "width=128.0"),
        ({"overflow": "drop"}, "overflow='drop'"),
        ({"on_non_monotonic": "ignore"}, "on_non_monotonic='ignore'"),
        ({"max_frames": 1}, "max_frames=1"),
        ({"max_bytes": 10}, "max_bytes=10"),
        ({"max_duration_s": -1.0}, "max_duration_s=-1.0"),
        ({"resize_mode": "fit"}, "resize_mode='fit'"),
        ({"min_frames": 0}, "min_frames=0"),
    ],
)
def test_config_validation_quotes_the_value(kw, needle):
    with pytest.raises(ValueError) as err:
        DemoConfig(**kw)
    assert needle in str(err.value)


def test_resample_nearest_by_timestamp():
    stamps = np.array([0, 30, 70, 100, 180, 200], np.int64) * MS  # irregular
    idx = resample_indices(stamps, fps=20.0)  # targets 0, 50, 100, 150, 200 ms
    # 50 ms: 30 and 70 are both 20 away (the earlier wins); 150 ms: 180 (30 away) beats 100 (50 away)
    assert idx.tolist() == [0, 1, 3, 4, 5]
    # 30 fps input -> 10 fps: every third frame
    stamps = np.round(np.arange(31) * 1e9 / 30).astype(np.int64)
    assert resample_indices(stamps, 10.0).tolist() == list(range(0, 31, 3))
    # slower input than the policy rate: frames are repeated (nearest), never invented
    stamps = np.arange(3, dtype=np.int64) * 500 * MS
    assert resample_indices(stamps, 4.0).tolist() == [0, 0, 1, 1, 2]


def test_process_demo_rate_resolution_and_hash():
    asm = DemoAssembler(DemoConfig(fps=10.0), source="topic")
    for i in range(31):  # 30 fps, 1 s
        asm.add_frame(frame(i, 48, 64), int(round(i * 1e9 / 30)))
    raw = asm.finish()
    demo = process_demo(raw, DemoConfig(fps=10.0))
    assert demo.frames.shape == (11, 128, 128, 3) and demo.frames.dtype == np.uint8
    assert demo.fps == 10.0 and demo.n_input_frames == 31 and demo.flow_mask is None
    assert [int(f[0, 0, 0]) for f in demo.frames] == list(range(0, 31, 3))
    assert demo.to_array4().shape == (11, 128, 128, 4) and demo.demo_id == demo_hash(demo.to_array4())
    # the hash is of the content: same frames -> same id, one pixel changed -> another id
    again = process_demo(
        RawDemo(raw.frames.copy(), raw.stamps_ns + 5_000_000_000, 31, 0, 1, "file:x"), DemoConfig(fps=10.0)
    )
    assert again.demo_id == demo.demo_id
    raw.frames[3, 0, 0, 0] ^= 1
    assert process_demo(raw, DemoConfig(fps=10.0)).demo_id != demo.demo_id


def test_crop_resize_mode_keeps_aspect():
    img = np.zeros((20, 60, 3), np.uint8)
    img[:, 20:40] = 255  # the centre third is white
    asm = DemoAssembler(small(resize_mode="crop"))
    asm.add_frame(img, 0)
    asm.add_frame(img, 100 * MS)
    raw = asm.finish()
    assert raw.frames.shape == (2, 16, 16, 3) and raw.frames.min() == 255  # only the centre remains


@pytest.mark.parametrize(
    "bad, needle",
    [
        (np.zeros((4, 4), np.uint8), "expected uint8 [H, W, 3]"),
        (np.zeros((4, 4, 3), np.float32), "float32"),
        (np.zeros((0, 4, 3), np.uint8), "zero-size frame"),
        (np.zeros((5000, 2, 3), np.uint8), "larger than max_image_side=4096"),
        (np.zeros((24, 33, 3), np.uint8), "frame size changed mid-demo"),
        ("not an array", "expected uint8"),
    ],
)
def test_bad_frames_refused_demo_goes_on(bad, needle):
    asm = DemoAssembler(small())
    asm.add_frame(frame(0), 0)
    with pytest.raises(FrameRefused) as err:
        asm.add_frame(bad, 50 * MS)
    assert needle in err.value.reason
    asm.add_frame(frame(1), 100 * MS)
    raw = asm.finish()
    assert raw.frames.shape[0] == 2 and raw.n_refused_frames == 1 and raw.n_input_frames == 3
    assert needle in raw.refusals[0]


def test_non_monotonic_drop_frame_or_refuse_demo():
    asm = DemoAssembler(small())
    feed(asm, 3)
    for stamp in (200 * MS, 150 * MS):  # equal, then earlier
        with pytest.raises(FrameRefused, match="non-monotonic stamp"):
            asm.add_frame(frame(9), stamp)
    asm.add_frame(frame(3), 300 * MS)
    assert asm.finish().n_refused_frames == 2

    asm = DemoAssembler(small(on_non_monotonic="refuse_demo"))
    feed(asm, 3)
    with pytest.raises(DemoRefused, match="non-monotonic stamp: 0.100000000 s <= previous 0.200000000 s"):
        asm.add_frame(frame(9), 100 * MS)
    with pytest.raises(DemoRefused, match="already refused"):
        asm.add_frame(frame(3), 300 * MS)
    with pytest.raises(DemoRefused, match="non-monotonic"):
        asm.finish()
    assert asm.empty  # reset after finish


def test_subsampling_keeps_memory_bounded_and_uniform():
    cfg = small(max_frames=10)
    asm = DemoAssembler(cfg)
    peak = 0
    for i in range(1000):
        asm.add_frame(frame(i), i * 10 * MS)
        peak = max(peak, asm.n_held)
    assert peak <= 10 and asm.held_bytes <= 10 * cfg.frame_bytes
    raw = asm.finish()
    k = raw.keep_every
    assert k == 128 and raw.n_input_frames == 1000
    # held frames are exactly every k-th input frame, uniformly spread over the whole video
    assert raw.stamps_ns.tolist() == [i * k * 10 * MS for i in range(len(raw.stamps_ns))]
    assert 5 <= len(raw.stamps_ns) <= 10 and raw.stamps_ns[-1] >= 0.75 * 999 * 10 * MS


def test_memory_bound_from_bytes():
    cfg = DemoConfig(height=16, width=16, max_frames=1000, max_bytes=16 * 16 * 3 * 8)
    assert cfg.capacity == 8
    asm = DemoAssembler(cfg)
    feed(asm, 100, period_ns=10 * MS)
    assert asm.held_bytes <= cfg.max_bytes


def test_oversized_video_refused_when_configured():
    asm = DemoAssembler(small(max_frames=10, overflow="refuse"))
    with pytest.raises(DemoRefused, match="oversized video: more than 10 frames"):
        feed(asm, 50)
    # output bound: too long at the policy rate
    raw = RawDemo(np.zeros((50, 16, 16, 3), np.uint8), np.arange(50, dtype=np.int64) * 100 * MS, 50, 0, 1, "t")
    with pytest.raises(DemoRefused, match="max_output_frames=20"):
        process_demo(raw, small(max_output_frames=20, overflow="refuse"))
    demo = process_demo(raw, small(max_output_frames=20))
    assert demo.n_frames == 20 and demo.fps == pytest.approx(10.0 * 19 / 49)


def test_duration_bound_and_too_short():
    asm = DemoAssembler(small(max_duration_s=1.0))
    feed(asm, 11)  # 0 .. 1.0 s: fine
    with pytest.raises(DemoRefused, match="longer than max_duration_s=1 s"):
        asm.add_frame(frame(11), 1100 * MS)
    asm = DemoAssembler(small())
    asm.add_frame(frame(0), 0)
    with pytest.raises(DemoRefused, match="too few frames: 1 accepted < min_frames=2"):
        asm.finish()
    with pytest.raises(DemoRefused, match="too few frames after resampling"):
        process_demo(
            RawDemo(np.zeros((3, 16, 16, 3), np.uint8), np.array([0, 1, 2]) * MS, 3, 0, 1, "t"), small(min_frames=2)
        )


def test_pluggable_preprocessor_output_checked():
    class Brighten:
        name = "brighten"

        def __call__(self, frames):
            return np.clip(frames.astype(int) + 10, 0, 255).astype(np.uint8), np.full(frames.shape[:3], 7, np.uint8)

    asm = DemoAssembler(small())
    feed(asm, 5)
    demo = process_demo(asm.finish(), small(), Brighten())
    assert demo.preprocessor == "brighten" and demo.flow_mask.shape == (5, 16, 16)
    assert int(demo.frames[2, 0, 0, 0]) == 12 and demo.to_array4()[..., 3].max() == 7
    assert ProcessedDemo.from_array4(demo.to_array4()).demo_id == demo.demo_id
    assert IdentityPreprocessor()(demo.frames)[1] is None


# ------------------------------------------------------------------ files
def _write_video(path: Path, frames: np.ndarray, fps: float, fourcc: str = "FFV1"):
    import cv2

    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (frames.shape[2], frames.shape[1]))
    assert vw.isOpened()
    for f in frames:
        vw.write(np.ascontiguousarray(f[:, :, ::-1]))
    vw.release()


def _gradient_frames(n=15, h=32, w=48):
    yy, xx = np.mgrid[0:h, 0:w]
    return np.stack(
        [np.stack([(xx * 5 + i * 9) % 256, yy * 7 % 256, np.full_like(xx, i * 13 % 256)], 2) for i in range(n)]
    ).astype(np.uint8)


def test_video_file_matches_same_frames(tmp_path):
    frames = _gradient_frames()
    path = tmp_path / "demo.avi"
    _write_video(path, frames, 15.0)
    cfg = small()
    from_file = process_demo(load_demo_file(path, cfg), cfg)
    asm = DemoAssembler(cfg)
    for i, f in enumerate(frames):
        asm.add_frame(f, int(round(i * 1e9 / 15.0)))
    from_frames = process_demo(asm.finish(), cfg)
    assert from_file.demo_id == from_frames.demo_id and from_file.n_frames == 10
    assert from_file.source.startswith("file:")
    # --fps override changes the stamps (and so the resampling)
    assert process_demo(load_demo_file(path, cfg, fps=30.0), cfg).n_frames == 5


def test_rosbag_matches_same_frames_and_counts_bad_messages(tmp_path):
    pytest.importorskip("rclpy")
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from vivla_ros.conversions import array_to_compressed_msg, array_to_image_msg

    frames = _gradient_frames(12)
    cfg = small()
    ts = get_typestore(Stores.ROS2_JAZZY)
    for storage in (StoragePlugin.SQLITE3, StoragePlugin.MCAP):
        bag = tmp_path / f"bag_{storage.name}"
        with Writer(bag, version=8, storage_plugin=storage) as w:
            conn = w.add_connection("/demo/video", "sensor_msgs/msg/Image", typestore=ts)
            other = w.add_connection("/camera/other", "sensor_msgs/msg/CompressedImage", typestore=ts)
            for i, f in enumerate(frames):
                t = 7_000_000_000 + i * 100 * MS
                w.write(conn, t, serialize_message(array_to_image_msg(f, "bgr8", stamp=t)))
                w.write(other, t, serialize_message(array_to_compressed_msg(f, "png", stamp=t)))
            bad = array_to_image_msg(frames[0], "rgb8", stamp=7_000_000_000 + 12 * 100 * MS)
            bad.step += 1
            w.write(conn, 8_300_000_000, serialize_message(bad))
        raw = load_demo_file(bag, cfg)
        assert raw.n_refused_frames == 1 and "step mismatch" in raw.refusals[0]
        demo = process_demo(raw, cfg)
        asm = DemoAssembler(cfg)
        for i, f in enumerate(frames):
            asm.add_frame(f, i * 100 * MS)
        assert demo.demo_id == process_demo(asm.finish(), cfg).demo_id
        assert demo.source.startswith("bag:")
        # the other topic by name (compressed png: lossless, so the same demo)
        assert process_demo(load_demo_file(bag, cfg, topic="/camera/other"), cfg).demo_id == demo.demo_id
        with pytest.raises(DemoRefused, match="no image topic '/nope'"):
            load_demo_file(bag, cfg, topic="/nope")


def test_file_paths_checked(tmp_path):
    with pytest.raises(DemoRefused, match="does not exist"):
        check_demo_path(tmp_path / "missing.mp4")
    with pytest.raises(DemoRefused, match="empty or invalid"):
        check_demo_path("")
    (tmp_path / "empty.mp4").write_bytes(b"")
    with pytest.raises(DemoRefused, match="is empty"):
        check_demo_path(tmp_path / "empty.mp4")
    with pytest.raises(DemoRefused, match="not a rosbag2"):
        check_demo_path(tmp_path)
    big = tmp_path / "big.mp4"
    big.write_bytes(b"x" * 2000)
    with pytest.raises(DemoRefused, match="max_file_bytes=1000"):
        check_demo_path(big, FileLimits(max_file_bytes=1000))
    inside = tmp_path / "root"
    inside.mkdir()
    link = inside / "link.mp4"
    link.symlink_to(big)  # a link out of the allowed folder is resolved first
    with pytest.raises(DemoRefused, match="outside the run folder"):
        check_demo_path(link, FileLimits(allowed_root=str(inside)))
    (inside / "ok.mp4").write_bytes(b"x" * 10)
    assert check_demo_path("ok.mp4", FileLimits(allowed_root=str(inside))) == (inside / "ok.mp4").resolve()
    fifo = tmp_path / "fifo.mp4"
    os.mkfifo(fifo)
    with pytest.raises(DemoRefused, match="not a regular file"):
        check_demo_path(fifo)
    with pytest.raises(DemoRefused, match="cannot open video file|no readable frames"):
        load_demo_file(big, small())  # not a video
    garbage_bag = tmp_path / "bad.db3"
    garbage_bag.write_bytes(b"SQLite format 3\x00" + b"\x00" * 100)
    with pytest.raises(DemoRefused, match="cannot read rosbag2"):
        load_demo_file(garbage_bag, small())


def test_long_video_file_bounded(tmp_path):
    frames = _gradient_frames(60, 16, 16)
    path = tmp_path / "long.avi"
    _write_video(path, frames, 30.0)
    with pytest.raises(DemoRefused, match="max_file_frames=50"):
        load_demo_file(path, small(), limits=FileLimits(max_file_frames=50))
    raw = load_demo_file(path, small(max_frames=8))
    assert raw.frames.shape[0] <= 8 and raw.keep_every == 8 and raw.n_input_frames == 60


def test_visaflow_stage_amplifies_inside_its_mask():
    from vivla_ros.core.demo_processing import ViSAFlowStage, make_preprocessor

    yy, xx = np.mgrid[0:64, 0:64]
    frames = []
    for i in range(8):  # a bright blob moving over a textured grey background
        img = np.stack([(xx * 2 + yy) % 40 + 80] * 3, axis=2).astype(np.float32)
        blob = ((xx - 12 - 5 * i) ** 2 + (yy - 32) ** 2) < 64
        img[blob] = (230, 60, 40)
        frames.append(img.astype(np.uint8))
    frames = np.stack(frames)
    stage = make_preprocessor("visaflow")
    assert isinstance(stage, ViSAFlowStage)
    out, mask = stage(frames)
    assert out.shape == frames.shape and out.dtype == np.uint8 and mask.shape == frames.shape[:3]
    assert set(np.unique(mask)) <= {0, 255} and 0 < (mask > 0).mean() < 0.5
    inside, outside = mask > 0, mask == 0
    f = frames.astype(float)
    assert np.abs(out[inside] - f[inside]).mean() < 1.0  # kept at full brightness
    assert np.abs(out[outside] - f[outside] / 2).mean() < 1.0  # the rest dimmed by 1 / (1 + alpha)
    out2, mask2 = stage(frames)  # state is reset per video: same result
    assert np.array_equal(out, out2) and np.array_equal(mask, mask2)
    cfg = DemoConfig(height=64, width=64)
    asm = DemoAssembler(cfg)
    for i, fr in enumerate(frames):
        asm.add_frame(fr, i * 100 * MS)
    demo = process_demo(asm.finish(), cfg, stage)
    assert demo.preprocessor == "visaflow" and np.array_equal(demo.flow_mask, mask)
