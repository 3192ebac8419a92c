"""Synthetic videos with known motion, for tests and ``--data synthetic`` until the real dataset format lands.

A "manipulator" shape moves over a noisy dark tinted background next to a static "task object". Two embodiments are
drawn differently: 0 = light red square, 1 = light blue circle (both brighter than the background).
Motion classes (MOTIONS): 0 right, 1 left, 2 down, 3 up. Everything is
deterministic in the seed. Segmentation ids: 0 background, SEG_MANIPULATOR, SEG_OBJECT.
"""

from __future__ import annotations

import numpy as np

MOTIONS = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]], dtype=np.float64)  # (dx, dy) unit steps
MOTION_NAMES = ("right", "left", "down", "up")
NUM_EMBODIMENTS = 2
SEG_MANIPULATOR = 1
SEG_OBJECT = 2
# both manipulators are brighter than the (dark) background in every channel, as an arm usually contrasts with its
# table; they differ in shape and hue (embodiment 0 light red square, 1 light blue circle)
_COLOURS = np.array([[250, 110, 110], [110, 140, 250]], dtype=np.float64)
_OBJECT_COLOUR = np.array([40, 190, 70], dtype=np.float64)


def shape_mask(size: int, centre: np.ndarray, embodiment: int, half: float) -> np.ndarray:
    """Boolean [size, size] mask of the manipulator: square (embodiment 0) or circle (1) around centre (x, y)."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
    dx, dy = xx + 0.5 - centre[0], yy + 0.5 - centre[1]
    if embodiment == 0:
        return (np.abs(dx) <= half) & (np.abs(dy) <= half)
    return dx * dx + dy * dy <= (half * 1.1) ** 2


class Scene:
    """One scene: background, object, manipulator appearance.
    ``render(pos) -> (rgb uint8 [H,W,3], seg int32 [H,W])``."""

    def __init__(self, size: int, embodiment: int, rng: np.random.Generator, textured: bool = True, noise: float = 4.0):
        self.size, self.embodiment, self.noise, self.rng = size, embodiment, noise, rng
        tint = rng.uniform(30, 85, size=3)
        yy, xx = np.mgrid[0:size, 0:size] / size
        grad = (np.sin(2 * np.pi * (xx * rng.uniform(0.3, 1.0) + rng.uniform())) * 8)[..., None]
        self.background = np.clip(tint + grad, 0, 255)  # [H, W, 3]
        self.half = size * 0.1
        self.obj_half = size * 0.07
        self.obj_pos = rng.uniform(self.obj_half + 1, size - self.obj_half - 1, size=2)
        # fixed texture of the manipulator, in the shape's own frame (moves with it)
        k = max(2, int(round(self.half)))
        self.texture = rng.uniform(-40, 5, size=(2 * k + 2, 2 * k + 2, 1)) if textured else None
        self.k = k

    def render(self, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = self.size
        img = self.background.copy()
        seg = np.zeros((s, s), dtype=np.int32)
        om = shape_mask(s, self.obj_pos, 0, self.obj_half)
        img[om] = _OBJECT_COLOUR
        seg[om] = SEG_OBJECT
        m = shape_mask(s, pos, self.embodiment, self.half)
        col = np.broadcast_to(_COLOURS[self.embodiment], img.shape).copy()
        if self.texture is not None:
            ys, xs = np.nonzero(m)
            # integer shift of the texture: exact for integer motion (the tests use integer displacements)
            ty = np.clip((ys - int(np.floor(pos[1])) + self.k), 0, self.texture.shape[0] - 1)
            tx = np.clip((xs - int(np.floor(pos[0])) + self.k), 0, self.texture.shape[1] - 1)
            col[ys, xs] += self.texture[ty, tx]
        img[m] = col[m]
        seg[m] = SEG_MANIPULATOR
        if self.noise > 0:
            img = img + self.rng.normal(0, self.noise, size=img.shape)
        return np.clip(img, 0, 255).astype(np.uint8), seg


def random_position(size: int, margin: float, rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(margin, size - margin, size=2)


def make_pair(size: int, embodiment: int, motion: int, displacement: float, seed: int):
    """One (I_t, I_{t+H}) pair -> (frame_t uint8 [H,W,3], frame_tH uint8 [H,W,3])."""
    rng = np.random.default_rng(seed)
    scene = Scene(size, embodiment, rng)
    margin = scene.half + displacement + 2
    start = random_position(size, margin, rng)
    end = start + MOTIONS[motion] * displacement
    return scene.render(start)[0], scene.render(end)[0]


def make_pairs(n: int, size: int = 64, displacement: float | None = None, seed: int = 0, embodiments=(0, 1)) -> dict:
    """n labelled pairs -> dict frame_t / frame_tH float32 [n,3,H,W] in [0,1], motion / embodiment int64 [n].

    ``displacement`` defaults to 1/8 of the image side.
    """
    displacement = size / 8.0 if displacement is None else displacement
    rng = np.random.default_rng(seed)
    motion = rng.integers(0, len(MOTIONS), size=n)
    emb = np.asarray(embodiments)[rng.integers(0, len(embodiments), size=n)]
    seeds = rng.integers(0, 2**31 - 1, size=n)
    a, b = zip(*(make_pair(size, int(e), int(m), displacement, int(s)) for e, m, s in zip(emb, motion, seeds)))
    to_chw = lambda x: np.ascontiguousarray(np.stack(x).transpose(0, 3, 1, 2), dtype=np.float32) / 255.0  # noqa: E731
    return {
        "frame_t": to_chw(a),
        "frame_tH": to_chw(b),
        "motion": motion.astype(np.int64),
        "embodiment": emb.astype(np.int64),
    }


def make_video(
    num_frames: int,
    size: int = 64,
    embodiment: int = 0,
    motions=None,
    speed: float = 2.0,
    seed: int = 0,
    start=None,
    noise: float = 4.0,
) -> dict:
    """A video whose manipulator moves ``speed`` px/frame along ``motions`` [T-1] (default: one random class).

    -> dict frames uint8 [T,H,W,3], seg int32 [T,H,W], positions float [T,2] (x, y of the centre), motions [T-1].
    """
    rng = np.random.default_rng(seed)
    scene = Scene(size, embodiment, rng, noise=noise)
    if motions is None:
        motions = np.full(num_frames - 1, rng.integers(0, len(MOTIONS)))
    motions = np.asarray(motions, dtype=np.int64)
    steps = MOTIONS[motions] * speed  # [T-1, 2]
    path = np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])  # [T, 2] relative
    if start is None:
        lo = scene.half + 2 - path.min(0)
        hi = size - scene.half - 2 - path.max(0)
        start = np.floor(rng.uniform(lo, np.maximum(hi, lo)))
    pos = np.asarray(start, dtype=np.float64)[None] + path
    frames, segs = zip(*(scene.render(p) for p in pos))
    return {"frames": np.stack(frames), "seg": np.stack(segs), "positions": pos, "motions": motions}


class SyntheticPairDataset:
    """Map-style dataset of labelled pairs (deterministic per index, so DistributedSampler shards it).

    Item: dict frame_t / frame_tH float32 [3,H,W] in [0,1], motion / embodiment int64 scalars.
    """

    def __init__(
        self, length: int = 20000, size: int = 64, displacement: float | None = None, seed: int = 0, embodiments=(0, 1)
    ):
        displacement = size / 8.0 if displacement is None else displacement  # default: 1/8 of the image side
        self.length, self.size, self.displacement, self.seed = length, size, displacement, seed
        self.embodiments = tuple(embodiments)

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, i: int) -> dict:
        rng = np.random.default_rng((self.seed, i))
        m = int(rng.integers(0, len(MOTIONS)))
        e = int(self.embodiments[int(rng.integers(0, len(self.embodiments)))])
        a, b = make_pair(self.size, e, m, self.displacement, int(rng.integers(0, 2**31 - 1)))
        chw = lambda x: np.ascontiguousarray(x.transpose(2, 0, 1), dtype=np.float32) / 255.0  # noqa: E731
        return {"frame_t": chw(a), "frame_tH": chw(b), "motion": np.int64(m), "embodiment": np.int64(e)}
