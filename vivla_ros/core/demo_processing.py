"""Demo-video processing, ROS-free: assemble frames with stamps, validate, bound, resample, preprocess.

Pipeline (the same for frames arriving over a topic, read from a video file or from a rosbag2):

1. ``DemoAssembler.add_frame(rgb, stamp_ns)``: one frame (uint8 [H, W, 3] RGB at any size) with its
   stamp. Checks: uint8 [H, W, 3], sides within ``max_image_side``, the same size as the demo's first
   frame, stamps strictly increasing (a non-monotonic frame is refused; ``on_non_monotonic`` decides
   whether the demo goes on or is refused), the stamp span within ``max_duration_s`` (a longer demo is
   refused). The frame is resized to the policy resolution on arrival, so what is held is
   ``capacity * height * width * 3`` bytes at most, where ``capacity = min(max_frames,
   max_bytes // (height*width*3))``. When more frames arrive than ``capacity``, ``overflow="subsample"``
   keeps a uniform subsample (every k-th frame, k doubling each time the buffer fills: memory stays
   bounded whatever the length), ``overflow="refuse"`` refuses the demo.
2. ``DemoAssembler.finish() -> RawDemo``: the held frames + stamps (``min_frames`` at least).
3. ``process_demo(raw, config, preprocessor) -> ProcessedDemo``: resampling by timestamp to the
   policy rate ``fps`` (nearest frame to ``t0 + k / fps``), a bound ``max_output_frames`` on the
   result (uniform subsample, lowering the effective fps, or refusal, per ``overflow``), then the
   preprocessing stage (ViSA-Flow: amplified frames + flow mask; or identity), then a content hash.

Files: ``iter_video_frames`` (OpenCV VideoCapture), ``iter_rosbag_frames`` (``rosbags``, no ROS
needed), ``load_demo_file`` (checks the path, then streams frames through the same assembler).
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, Protocol

import numpy as np

#: labels of the processed-demo multi-array ([T, H, W, 4]: RGB + flow mask)
PROCESSED_LABELS: tuple[str, str, str, str] = ("frame", "height", "width", "channel")
OVERFLOW_MODES = ("subsample", "refuse")
NON_MONOTONIC_MODES = ("drop_frame", "refuse_demo")
RESIZE_MODES = ("stretch", "crop")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".webm", ".m4v", ".mpg", ".mpeg", ".gif")
BAG_SUFFIXES = (".db3", ".mcap")


class DemoRefused(ValueError):
    """The whole demo is refused (``reason`` says why)."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


class FrameRefused(ValueError):
    """One frame is refused; the demo goes on."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


@dataclass
class DemoConfig:
    """How a demo is validated, bounded and processed."""

    fps: float = 10.0  # policy frame rate the demo is resampled to (Hz)
    height: int = 128  # policy image height (px); ViSA-Flow's bench resolution
    width: int = 128  # policy image width (px)
    resize_mode: str = "stretch"  # "stretch": whole frame to HxW; "crop": centre crop to the aspect first
    max_frames: int = 600  # bound on frames held while assembling (see ``overflow``)
    max_bytes: int = 64 * 1024 * 1024  # bound on bytes of frames held while assembling
    max_duration_s: float = 120.0  # a demo whose stamps span more than this is refused (s)
    max_output_frames: int = 256  # bound on frames of the processed demo (see ``overflow``)
    min_frames: int = 2  # fewer accepted frames than this: the demo is refused
    overflow: str = "subsample"  # too many frames: "subsample" uniformly (bounded memory) or "refuse"
    on_non_monotonic: str = "drop_frame"  # a stamp <= the previous one: "drop_frame" or "refuse_demo"
    max_image_side: int = 4096  # frames with a side larger than this are refused (px)

    def __post_init__(self) -> None:
        if not (isinstance(self.fps, (int, float)) and math.isfinite(self.fps) and 0.1 <= self.fps <= 1000):
            raise ValueError(f"fps={self.fps!r} must be a finite number in [0.1, 1000]")
        for name in ("height", "width"):
            v = getattr(self, name)
            if not isinstance(v, int) or not 8 <= v <= 1024:
                raise ValueError(f"{name}={v!r} must be an int in [8, 1024]")
        if self.resize_mode not in RESIZE_MODES:
            raise ValueError(f"resize_mode={self.resize_mode!r} must be one of {RESIZE_MODES}")
        for name, lo in (("max_frames", 2), ("max_output_frames", 2), ("min_frames", 1), ("max_image_side", 8)):
            v = getattr(self, name)
            if not isinstance(v, int) or v < lo:
                raise ValueError(f"{name}={v!r} must be an int >= {lo}")
        if self.min_frames > self.max_output_frames:
            raise ValueError(f"min_frames={self.min_frames} > max_output_frames={self.max_output_frames}")
        if not isinstance(self.max_bytes, int) or self.max_bytes < 2 * self.frame_bytes:
            raise ValueError(f"max_bytes={self.max_bytes!r} must be an int >= 2 frames ({2 * self.frame_bytes} bytes)")
        if not (
            isinstance(self.max_duration_s, (int, float))
            and math.isfinite(self.max_duration_s)
            and self.max_duration_s > 0
        ):
            raise ValueError(f"max_duration_s={self.max_duration_s!r} must be a finite number > 0")
        if self.overflow not in OVERFLOW_MODES:
            raise ValueError(f"overflow={self.overflow!r} must be one of {OVERFLOW_MODES}")
        if self.on_non_monotonic not in NON_MONOTONIC_MODES:
            raise ValueError(f"on_non_monotonic={self.on_non_monotonic!r} must be one of {NON_MONOTONIC_MODES}")

    @property
    def frame_bytes(self) -> int:
        """Bytes of one held frame (policy resolution, RGB)."""
        return int(self.height) * int(self.width) * 3

    @property
    def capacity(self) -> int:
        """How many frames the assembler holds at most."""
        return max(2, min(self.max_frames, self.max_bytes // self.frame_bytes))


# ------------------------------------------------------------------------------------------ frames
def resize_frame(rgb: np.ndarray, height: int, width: int, mode: str = "stretch") -> np.ndarray:
    """uint8 [h, w, 3] -> uint8 [height, width, 3] (INTER_AREA when shrinking, linear when growing)."""
    import cv2

    if mode == "crop":
        h, w = rgb.shape[:2]
        target = width / height
        if w / h > target:  # too wide
            cw = max(1, int(round(h * target)))
            x0 = (w - cw) // 2
            rgb = rgb[:, x0 : x0 + cw]
        else:
            ch = max(1, int(round(w / target)))
            y0 = (h - ch) // 2
            rgb = rgb[y0 : y0 + ch]
    if rgb.shape[0] == height and rgb.shape[1] == width:
        return np.ascontiguousarray(rgb)
    shrink = rgb.shape[0] * rgb.shape[1] > height * width
    out = cv2.resize(
        np.ascontiguousarray(rgb), (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    )
    return out


@dataclass
class RawDemo:
    """Frames of one demo as assembled (policy resolution, before resampling)."""

    frames: np.ndarray  # uint8 [N, H, W, 3] RGB
    stamps_ns: np.ndarray  # int64 [N], strictly increasing
    n_input_frames: int  # frames offered (accepted + refused + subsampled away)
    n_refused_frames: int  # frames refused (bad image, non-monotonic stamp, ...)
    keep_every: int  # subsampling factor applied while assembling (1: none)
    source: str  # "topic", "file:<path>", "bag:<path>"
    refusals: list[str] = field(default_factory=list)  # the first few distinct frame refusal reasons


class DemoAssembler:
    """Accumulates the frames of one demo with bounded memory (see the module docstring)."""

    MAX_REASONS = 5

    def __init__(self, config: DemoConfig | None = None, source: str = "topic", session: int | None = None):
        self.config = config or DemoConfig()
        #: the ingest node's number of this demo (its statuses carry it), or None
        self.session = session
        self.reset(source)

    def reset(self, source: str | None = None) -> None:
        """Forget the current demo."""
        if source is not None:
            self.source = source
        self._frames: list[np.ndarray] = []
        self._stamps: list[int] = []
        self._first_ns: int | None = None
        self._last_ns: int | None = None
        self._first_shape: tuple[int, int] | None = None
        self._index = 0  # accepted frames seen (before subsampling)
        self.keep_every = 1
        self.n_input = 0
        self.n_refused = 0
        self.refusals: list[str] = []
        self.refused_reason: str | None = None  # set once the whole demo is refused

    # ---------------------------------------------------------------- state
    @property
    def n_held(self) -> int:
        return len(self._frames)

    @property
    def n_accepted(self) -> int:
        return self._index

    @property
    def empty(self) -> bool:
        return self.n_input == 0

    @property
    def held_bytes(self) -> int:
        return self.n_held * self.config.frame_bytes

    def _refuse_demo(self, reason: str) -> DemoRefused:
        self.refused_reason = reason
        self._frames.clear()
        self._stamps.clear()
        return DemoRefused(reason)

    def note_refused(self, reason: str) -> None:
        """Count a frame refused before it reached the assembler (e.g. a bad message)."""
        self.n_input += 1
        self.n_refused += 1
        if reason not in self.refusals and len(self.refusals) < self.MAX_REASONS:
            self.refusals.append(reason)

    # ---------------------------------------------------------------- frames
    def add_frame(self, rgb: np.ndarray, stamp_ns: int) -> bool:
        """Offer one frame; True when held, False when subsampled away.

        Raises FrameRefused (this frame only) or DemoRefused (the demo; later frames are refused too).
        """
        cfg = self.config
        if self.refused_reason is not None:
            self.n_input += 1
            self.n_refused += 1
            raise DemoRefused(f"demo already refused: {self.refused_reason}")
        try:
            if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
                desc = f"{rgb.dtype} {rgb.shape}" if isinstance(rgb, np.ndarray) else type(rgb).__name__
                raise FrameRefused(f"frame is {desc}, expected uint8 [H, W, 3]")
            h, w = int(rgb.shape[0]), int(rgb.shape[1])
            if h == 0 or w == 0:
                raise FrameRefused(f"zero-size frame {w}x{h}")
            if h > cfg.max_image_side or w > cfg.max_image_side:
                raise FrameRefused(f"frame {w}x{h} larger than max_image_side={cfg.max_image_side}")
            if self._first_shape is not None and (h, w) != self._first_shape:
                raise FrameRefused(
                    f"frame size changed mid-demo: {w}x{h}, the demo's first frame was "
                    f"{self._first_shape[1]}x{self._first_shape[0]}"
                )
            stamp_ns = int(stamp_ns)
            if self._last_ns is not None and stamp_ns <= self._last_ns:
                reason = f"non-monotonic stamp: {stamp_ns * 1e-9:.9f} s <= previous {self._last_ns * 1e-9:.9f} s"
                if cfg.on_non_monotonic == "refuse_demo":
                    self.n_input += 1
                    self.n_refused += 1
                    raise self._refuse_demo(reason)
                raise FrameRefused(reason)
            if self._first_ns is not None and (stamp_ns - self._first_ns) > cfg.max_duration_s * 1e9:
                self.n_input += 1
                self.n_refused += 1
                raise self._refuse_demo(
                    f"demo longer than max_duration_s={cfg.max_duration_s:g} s "
                    f"({(stamp_ns - self._first_ns) * 1e-9:.3f} s at frame {self.n_input})"
                )
        except FrameRefused as exc:
            self.note_refused(exc.reason)
            raise
        self.n_input += 1
        if self._first_ns is None:
            self._first_ns = stamp_ns
            self._first_shape = (h, w)
        self._last_ns = stamp_ns
        index = self._index
        self._index += 1
        if index % self.keep_every:
            return False
        if len(self._frames) >= cfg.capacity:
            if cfg.overflow == "refuse":
                raise self._refuse_demo(
                    f"oversized video: more than {cfg.capacity} frames (max_frames={cfg.max_frames}, "
                    f"max_bytes={cfg.max_bytes}) and overflow='refuse'"
                )
            # keep every other held frame: held indices become multiples of 2k
            self._frames = self._frames[::2]
            self._stamps = self._stamps[::2]
            self.keep_every *= 2
            if index % self.keep_every:
                return False
        self._frames.append(resize_frame(rgb, cfg.height, cfg.width, cfg.resize_mode))
        self._stamps.append(stamp_ns)
        return True

    def finish(self) -> RawDemo:
        """The assembled demo; raises DemoRefused when refused or too short. The assembler is reset."""
        try:
            if self.refused_reason is not None:
                raise DemoRefused(self.refused_reason)
            if self.n_held < self.config.min_frames:
                more = f"; refused frames: {self.n_refused} ({'; '.join(self.refusals)})" if self.n_refused else ""
                raise DemoRefused(f"too few frames: {self.n_held} accepted < min_frames={self.config.min_frames}{more}")
            return RawDemo(
                frames=np.stack(self._frames),
                stamps_ns=np.asarray(self._stamps, np.int64),
                n_input_frames=self.n_input,
                n_refused_frames=self.n_refused,
                keep_every=self.keep_every,
                source=self.source,
                refusals=list(self.refusals),
            )
        finally:
            self.reset()


# Backwards-friendly alias: the brief calls it a buffer too.
DemoBuffer = DemoAssembler


# ------------------------------------------------------------------------------------------ preprocessing
class Preprocessor(Protocol):
    """A stage frames [T, H, W, 3] uint8 -> (frames [T, H, W, 3] uint8, mask [T, H, W] uint8 or None)."""

    name: str

    def __call__(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]: ...


class IdentityPreprocessor:
    """No preprocessing: frames pass through, no flow mask."""

    name = "identity"

    def __call__(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        return frames, None


class ViSAFlowStage:
    """ViSA-Flow preprocessing (``models.visaflow``, numpy/OpenCV, no weights) with a mask source.

    Per frame (``ViSAFlowPreprocessor.step``): grounding mask (default: the weight-free
    ``SaliencyMaskSource``, for real videos) -> LK point tracks -> amplification mask M_t (discs around the
    tracked points, Eq. 1) -> amplified frame o_t (1 + alpha M_t) (Eq. 2, renormalised to [0, 1]).
    Returns the amplified frames as uint8 RGB and M_t as a uint8 mask (0 / 255). ``kwargs`` go to
    ``models.visaflow.ViSAFlowPreprocessor`` (radius, alpha, stride, ...). Tracker state is reset per video.
    """

    name = "visaflow"

    def __init__(self, mask_source=None, **kwargs):
        from models.visaflow import SaliencyMaskSource, ViSAFlowPreprocessor

        self._impl = ViSAFlowPreprocessor(mask_source if mask_source is not None else SaliencyMaskSource(), **kwargs)

    def __call__(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        frames = np.asarray(frames)
        if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[3] != 3:
            raise ValueError(f"frames {frames.dtype} {frames.shape} are not uint8 [T, H, W, 3]")
        self._impl.reset()
        out = np.empty(frames.shape, np.uint8)  # [T, H, W, 3]
        mask = np.empty(frames.shape[:3], np.uint8)  # [T, H, W]
        for t in range(frames.shape[0]):
            ff = self._impl.step(np.ascontiguousarray(frames[t]))
            out[t] = np.clip(ff.amplified * 255.0 + 0.5, 0, 255).astype(np.uint8)  # [H, W, 3]
            mask[t] = np.where(ff.amp_mask > 0.5, 255, 0).astype(np.uint8)  # M_t [H, W]
        return out, mask


def make_preprocessor(name: str) -> Preprocessor:
    """'identity' or 'visaflow'."""
    if name == "identity":
        return IdentityPreprocessor()
    if name == "visaflow":
        try:
            return ViSAFlowStage()
        except ImportError as exc:
            raise ValueError(f"preprocess='visaflow' needs models.visaflow, which cannot be imported: {exc}") from None
    raise ValueError(f"preprocess={name!r} must be 'identity' or 'visaflow'")


# ------------------------------------------------------------------------------------------ output
@dataclass
class ProcessedDemo:
    """A demo ready for the policy."""

    frames: np.ndarray  # uint8 [T, H, W, 3] RGB (ViSA-Flow amplified) at the policy rate
    flow_mask: np.ndarray | None  # uint8 [T, H, W] ViSA-Flow mask (0..255), None without ViSA-Flow
    fps: float  # frame rate of ``frames`` (the policy rate, lower if subsampled to max_output_frames)
    source: str  # "topic", "file:<path>", "bag:<path>", "msg"
    n_input_frames: int  # frames offered to the assembler
    demo_id: str  # content hash of the 4-channel array (see ``demo_hash``)
    n_refused_frames: int = 0  # frames refused while assembling
    preprocessor: str = "identity"  # the preprocessing stage used

    def to_array4(self) -> np.ndarray:
        """uint8 [T, H, W, 4]: RGB + flow mask (zeros without one); what /demo/processed carries."""
        t, h, w, _ = self.frames.shape
        mask = self.flow_mask if self.flow_mask is not None else np.zeros((t, h, w), np.uint8)
        return np.ascontiguousarray(np.concatenate([self.frames, mask[..., None]], axis=3))

    @classmethod
    def from_array4(cls, arr: np.ndarray, fps: float = 10.0, source: str = "msg") -> "ProcessedDemo":
        """The inverse of ``to_array4`` (the mask is kept even when all zeros)."""
        arr = np.asarray(arr)
        if arr.dtype != np.uint8 or arr.ndim != 4 or arr.shape[3] != 4:
            raise ValueError(f"processed demo array {arr.dtype} {arr.shape} is not uint8 [T, H, W, 4]")
        return cls(
            frames=np.ascontiguousarray(arr[..., :3]),
            flow_mask=np.ascontiguousarray(arr[..., 3]),
            fps=float(fps),
            source=source,
            n_input_frames=int(arr.shape[0]),
            demo_id=demo_hash(arr),
        )

    @property
    def n_frames(self) -> int:
        return int(self.frames.shape[0])

    def summary(self) -> dict:
        """JSON-friendly description (no pixel data)."""
        return {
            "demo_id": self.demo_id,
            "n_frames": self.n_frames,
            "fps": round(self.fps, 6),
            "height": int(self.frames.shape[1]),
            "width": int(self.frames.shape[2]),
            "source": self.source,
            "n_input_frames": self.n_input_frames,
            "n_refused_frames": self.n_refused_frames,
            "preprocessor": self.preprocessor,
            "has_flow_mask": self.flow_mask is not None,
        }


def demo_hash(arr4: np.ndarray) -> str:
    """Content hash of a [T, H, W, 4] uint8 array: sha256 of shape + bytes, first 16 hex digits."""
    h = hashlib.sha256(repr(tuple(int(s) for s in arr4.shape)).encode())
    h.update(np.ascontiguousarray(arr4).tobytes())
    return h.hexdigest()[:16]


def resample_indices(stamps_ns: np.ndarray, fps: float) -> np.ndarray:
    """Indices of the frames nearest to ``t0 + k / fps`` for k = 0 .. floor(span * fps).

    Ties go to the earlier frame. int64 [K].
    """
    stamps = np.asarray(stamps_ns, np.int64)
    t0 = int(stamps[0])
    span = int(stamps[-1]) - t0
    n_out = int(math.floor(span * fps / 1e9 + 1e-9)) + 1
    targets = t0 + np.round(np.arange(n_out, dtype=np.float64) * (1e9 / fps)).astype(np.int64)
    right = np.clip(np.searchsorted(stamps, targets, side="left"), 0, len(stamps) - 1)
    left = np.clip(right - 1, 0, len(stamps) - 1)
    pick_left = (targets - stamps[left]) <= (stamps[right] - targets)
    return np.where(pick_left, left, right).astype(np.int64)


def resample_demo(raw: RawDemo, config: DemoConfig | None = None) -> tuple[np.ndarray, float]:
    """Resample to ``config.fps``, bounded to ``max_output_frames`` -> (frames uint8 [T, H, W, 3], fps).
    Raises DemoRefused (too many frames with overflow='refuse', too few frames)."""
    cfg = config or DemoConfig()
    idx = resample_indices(raw.stamps_ns, cfg.fps)
    fps = float(cfg.fps)
    if len(idx) > cfg.max_output_frames:
        if cfg.overflow == "refuse":
            raise DemoRefused(
                f"oversized video: {len(idx)} frames at {cfg.fps:g} fps > max_output_frames="
                f"{cfg.max_output_frames} and overflow='refuse'"
            )
        pick = np.round(np.linspace(0, len(idx) - 1, cfg.max_output_frames)).astype(np.int64)
        fps = cfg.fps * (cfg.max_output_frames - 1) / (len(idx) - 1)
        idx = idx[pick]
    if len(idx) < cfg.min_frames:
        raise DemoRefused(
            f"too few frames after resampling to {cfg.fps:g} fps: {len(idx)} < "
            f"min_frames={cfg.min_frames} (the demo spans "
            f"{(raw.stamps_ns[-1] - raw.stamps_ns[0]) * 1e-9:.3f} s)"
        )
    return np.ascontiguousarray(raw.frames[idx]), fps  # [T, H, W, 3]


def process_demo(
    raw: RawDemo, config: DemoConfig | None = None, preprocessor: Preprocessor | None = None
) -> ProcessedDemo:
    """Resample to ``config.fps``, bound to ``max_output_frames``, preprocess, hash. Raises DemoRefused."""
    pre = preprocessor or IdentityPreprocessor()
    frames, fps = resample_demo(raw, config)
    out_frames, mask = pre(frames)
    demo = ProcessedDemo(
        frames=out_frames,
        flow_mask=mask,
        fps=fps,
        source=raw.source,
        n_input_frames=raw.n_input_frames,
        demo_id="",
        n_refused_frames=raw.n_refused_frames,
        preprocessor=getattr(pre, "name", type(pre).__name__),
    )
    demo.demo_id = demo_hash(demo.to_array4())
    return demo


# ------------------------------------------------------------------------------------------ files
@dataclass
class FileLimits:
    """Bounds on demo files."""

    max_file_bytes: int = 2 * 1024**3  # larger files (or bag folders) are refused (bytes)
    max_file_frames: int = 100_000  # a video whose container says more frames is refused
    default_fps: float = 30.0  # stamps for a video whose container has no usable frame rate (Hz)
    allowed_root: str = ""  # when set, demo files must resolve inside this folder

    def __post_init__(self) -> None:
        if not isinstance(self.max_file_bytes, int) or self.max_file_bytes <= 0:
            raise ValueError(f"max_file_bytes={self.max_file_bytes!r} must be an int > 0")
        if not isinstance(self.max_file_frames, int) or self.max_file_frames <= 0:
            raise ValueError(f"max_file_frames={self.max_file_frames!r} must be an int > 0")
        if not (
            isinstance(self.default_fps, (int, float)) and math.isfinite(self.default_fps) and self.default_fps > 0
        ):
            raise ValueError(f"default_fps={self.default_fps!r} must be a finite number > 0")


def is_bag_path(path: Path) -> bool:
    """A rosbag2 folder (with metadata.yaml) or a .db3/.mcap file."""
    return (path.is_dir() and (path / "metadata.yaml").is_file()) or path.suffix.lower() in BAG_SUFFIXES


def check_demo_path(path: str | os.PathLike, limits: FileLimits | None = None) -> Path:
    """Resolve and check a demo file path (``vivla_ros.core.paths``); raises DemoRefused with the reason.

    Accepted: a readable regular video file, a .db3/.mcap file, or a rosbag2 folder (with metadata.yaml);
    not empty, within ``max_file_bytes`` (a folder: the sum of its files); inside ``allowed_root`` when that
    is set (``~``, ``..`` and symlinks resolved first). FIFOs, sockets and devices are refused.
    """
    from vivla_ros.core.paths import PathRefused, check_readable_dir, check_readable_file, resolve_inside

    lim = limits or FileLimits()
    try:
        if lim.allowed_root:
            p = resolve_inside(path, lim.allowed_root, what="demo file", must_exist=True)
        else:
            text = os.fspath(path) if isinstance(path, (str, os.PathLike)) else path
            if not isinstance(text, str) or not text.strip():
                raise PathRefused(f"demo file path {text!r} is empty or invalid")
            p = Path(text).expanduser()
        if p.is_dir():
            p = check_readable_dir(p, what="demo folder")
            if not (p / "metadata.yaml").is_file():
                raise PathRefused(f"demo path {str(p)!r} is a folder but not a rosbag2 (no metadata.yaml)")
            size = sum(f.stat().st_size for f in p.iterdir() if f.is_file())
        else:
            p = check_readable_file(p, 1 << 62, what="demo file")
            size = p.stat().st_size
    except PathRefused as exc:
        raise DemoRefused(exc.reason) from None
    except OSError as exc:
        raise DemoRefused(f"demo file {os.fspath(path)!r} cannot be read: {exc}") from None
    if size == 0:
        raise DemoRefused(f"demo file {str(p)!r} is empty")
    if size > lim.max_file_bytes:
        raise DemoRefused(f"demo file {str(p)!r} is {size} bytes > max_file_bytes={lim.max_file_bytes}")
    return p


FrameItem = tuple  # (rgb uint8 [H, W, 3] | FrameRefused, stamp_ns)


def iter_video_frames(
    path: str | os.PathLike, *, fps: float | None = None, limits: FileLimits | None = None, max_side: int = 4096
) -> Iterator[tuple[np.ndarray, int]]:
    """Frames of a video file (OpenCV) as (rgb uint8 [H, W, 3], stamp_ns = round(i * 1e9 / fps)).

    ``fps`` overrides the container's rate. Raises DemoRefused when the file cannot be opened or its
    frame count / size exceed the bounds.
    """
    import cv2

    lim = limits or FileLimits()
    cap = cv2.VideoCapture(os.fspath(path))
    try:
        if not cap.isOpened():
            raise DemoRefused(f"cannot open video file {os.fspath(path)!r} (not a video OpenCV can read)")
        n = cap.get(cv2.CAP_PROP_FRAME_COUNT)
        if math.isfinite(n) and n > lim.max_file_frames:
            raise DemoRefused(f"video has {int(n)} frames > max_file_frames={lim.max_file_frames}")
        w, h = cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)
        if w > max_side or h > max_side:
            raise DemoRefused(f"video frames are {int(w)}x{int(h)} > max_image_side={max_side}")
        rate = fps if fps else cap.get(cv2.CAP_PROP_FPS)
        if not (rate and math.isfinite(rate) and 0 < rate <= 1000):
            rate = lim.default_fps
        i = 0
        while True:
            ok, bgr = cap.read()
            if not ok or bgr is None:
                break
            if i >= lim.max_file_frames:
                raise DemoRefused(f"video has more than max_file_frames={lim.max_file_frames} frames")
            if bgr.ndim == 2:
                bgr = np.repeat(bgr[:, :, None], 3, axis=2)
            yield np.ascontiguousarray(bgr[:, :, ::-1]), int(round(i * 1e9 / rate))
            i += 1
        if i == 0:
            raise DemoRefused(f"video file {os.fspath(path)!r} has no readable frames")
    finally:
        cap.release()


def video_fps(path: str | os.PathLike, default: float = 30.0) -> float:
    """The container's frame rate (``default`` when missing)."""
    import cv2

    cap = cv2.VideoCapture(os.fspath(path))
    try:
        rate = cap.get(cv2.CAP_PROP_FPS) if cap.isOpened() else 0.0
    finally:
        cap.release()
    return float(rate) if rate and math.isfinite(rate) and 0 < rate <= 1000 else float(default)


IMAGE_MSGTYPE = "sensor_msgs/msg/Image"
COMPRESSED_MSGTYPE = "sensor_msgs/msg/CompressedImage"


def _bag_reader_path(path: Path) -> Path:
    # rosbags' Reader takes the bag folder; a bare .db3/.mcap inside one is mapped to its folder
    if path.is_file() and (path.parent / "metadata.yaml").is_file():
        return path.parent
    return path


def iter_rosbag_frames(
    path: str | os.PathLike, topic: str = "/demo/video", *, max_side: int = 4096, limits: FileLimits | None = None
) -> Iterator[tuple[np.ndarray | FrameRefused, int]]:
    """Frames of a rosbag2 (sqlite3 or mcap, read with ``rosbags``; no ROS needed).

    Yields (rgb uint8 [H, W, 3], stamp_ns) for each Image/CompressedImage message on ``topic``, or
    (FrameRefused, stamp_ns) for a message that fails validation (the caller counts it). The stamp
    is the header stamp, or the bag's receive time when the header stamp is zero. When ``topic`` is
    not in the bag but exactly one image topic is, that one is used. Raises DemoRefused when the bag
    cannot be read or has no image topic.
    """
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    from vivla_ros.core.image_decoding import ImageValidationError, compressed_msg_to_array, image_msg_to_array

    lim = limits or FileLimits()
    p = _bag_reader_path(Path(path))
    typestore = get_typestore(Stores.ROS2_JAZZY)
    try:
        reader = Reader(p)
        reader.open()
    except Exception as exc:  # rosbags raises several kinds for unreadable bags
        raise DemoRefused(f"cannot read rosbag2 {str(p)!r}: {exc}") from None
    try:
        image_conns = [c for c in reader.connections if c.msgtype in (IMAGE_MSGTYPE, COMPRESSED_MSGTYPE)]
        conns = [c for c in image_conns if c.topic == topic]
        if not conns:
            topics = sorted({c.topic for c in image_conns})
            if len(topics) == 1:
                conns = image_conns
            else:
                raise DemoRefused(f"rosbag2 {str(p)!r} has no image topic {topic!r} (image topics: {topics})")
        count = sum(c.msgcount for c in conns)
        if count > lim.max_file_frames:
            raise DemoRefused(f"bag topic has {count} messages > max_file_frames={lim.max_file_frames}")
        for conn, t_ns, raw in reader.messages(connections=conns):
            try:
                msg = typestore.deserialize_cdr(raw, conn.msgtype)
            except Exception as exc:
                yield FrameRefused(f"undecodable bag message ({exc.__class__.__name__})"), int(t_ns)
                continue
            stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
            stamp = stamp if stamp > 0 else int(t_ns)
            try:
                if conn.msgtype == IMAGE_MSGTYPE:
                    rgb = image_msg_to_array(msg, max_width=max_side, max_height=max_side)
                else:
                    rgb = compressed_msg_to_array(msg, max_width=max_side, max_height=max_side)
            except ImageValidationError as exc:
                yield FrameRefused(str(exc)), stamp
                continue
            yield rgb, stamp
    finally:
        reader.close()


def assemble(
    frames: Iterable[tuple[np.ndarray | FrameRefused, int]],
    assembler: DemoAssembler,
    progress: Callable[[int], None] | None = None,
) -> RawDemo:
    """Feed (frame or FrameRefused, stamp_ns) items through ``assembler`` and finish. Raises DemoRefused."""
    for i, (rgb, stamp) in enumerate(frames):
        if isinstance(rgb, FrameRefused):
            assembler.note_refused(rgb.reason)
            continue
        try:
            assembler.add_frame(rgb, stamp)
        except FrameRefused:
            pass  # counted by the assembler
        except DemoRefused:
            assembler.reset()
            raise
        if progress is not None:
            progress(i)
    return assembler.finish()


def load_demo_file(
    path: str | os.PathLike,
    config: DemoConfig | None = None,
    *,
    limits: FileLimits | None = None,
    topic: str = "/demo/video",
    fps: float | None = None,
    progress: Callable[[int], None] | None = None,
) -> RawDemo:
    """Check ``path`` and assemble its frames (video file or rosbag2). Raises DemoRefused.

    The frames go through the same ``DemoAssembler`` (same validation and bounds) as frames over the
    topic, so the processed demo is the same as that of the same frames and stamps published live.
    """
    cfg = config or DemoConfig()
    lim = limits or FileLimits()
    p = check_demo_path(path, lim)
    if is_bag_path(p):
        asm = DemoAssembler(cfg, source=f"bag:{p}")
        return assemble(iter_rosbag_frames(p, topic, max_side=cfg.max_image_side, limits=lim), asm, progress)
    asm = DemoAssembler(cfg, source=f"file:{p}")
    return assemble(iter_video_frames(p, fps=fps, limits=lim, max_side=cfg.max_image_side), asm, progress)


def load_video_file(path: str | os.PathLike, config: DemoConfig | None = None, **kw) -> RawDemo:
    """A video file (OpenCV) -> RawDemo through the assembler (see ``load_demo_file``)."""
    return load_demo_file(path, config, **kw)


def load_rosbag(path: str | os.PathLike, topic: str = "/demo/video", config: DemoConfig | None = None, **kw) -> RawDemo:
    """A rosbag2 -> RawDemo through the assembler (see ``load_demo_file``)."""
    return load_demo_file(path, config, topic=topic, **kw)
