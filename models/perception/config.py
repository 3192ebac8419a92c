"""Configs of the perception stack: the segmenter network, its training recipe, token extraction and the flow.

Each field has one documented line; ``__post_init__`` refuses a bad value and quotes it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

#: segmentation classes, by index
CLASSES: tuple[str, ...] = ("background", "effector", "solid", "flat")
#: heatmap channels, by index: the effector's tip point, solid objects' centres, flat targets' centres, and the
#: centres of the objects the effector touches (contact is learned from the sim's contact labels)
HEATMAPS: tuple[str, ...] = ("tip", "solid_centre", "flat_centre", "touched_centre")


def _check(cond: bool, name: str, value, need: str) -> None:
    if not cond:
        raise ValueError(f"{name} must be {need}, got {value!r}")


@dataclass
class SegmenterConfig:
    """The tiny U-Net (``models.perception.segmenter.TinyUNet``)."""

    #: input side, px: frames are resized to image_size x image_size
    image_size: int = 128
    #: channels of the first (stride-2) stage; the next two stages have 2x and 3x as many
    base_channels: int = 16
    #: outputs are predicted at image_size / output_stride (then upsampled for masks)
    output_stride: int = 2
    #: Gaussian sigma of the heatmap targets, px of the input image
    heatmap_sigma: float = 1.5

    def __post_init__(self) -> None:
        _check(
            isinstance(self.image_size, int) and 32 <= self.image_size <= 512 and self.image_size % 16 == 0,
            "SegmenterConfig.image_size",
            self.image_size,
            "an int in [32, 512], a multiple of 16",
        )
        _check(
            isinstance(self.base_channels, int) and 4 <= self.base_channels <= 128,
            "SegmenterConfig.base_channels",
            self.base_channels,
            "an int in [4, 128]",
        )
        _check(self.output_stride in (1, 2), "SegmenterConfig.output_stride", self.output_stride, "1 or 2")
        _check(
            0.3 <= float(self.heatmap_sigma) <= 8.0,
            "SegmenterConfig.heatmap_sigma",
            self.heatmap_sigma,
            "in [0.3, 8] px",
        )

    @property
    def n_outputs(self) -> int:
        return len(CLASSES) + len(HEATMAPS)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "SegmenterConfig":
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"SegmenterConfig: unknown fields {unknown}")
        return cls(**d)


@dataclass
class SegmenterTrainConfig:
    """The segmenter's training recipe (``vivla train segmenter``)."""

    #: optimizer steps (the run also stops at time_budget_s)
    steps: int = 1500
    #: images per step
    batch_size: int = 24
    #: AdamW learning rate (cosine decay to 5% after warmup)
    lr: float = 3e-3
    #: linear warmup steps
    warmup_steps: int = 50
    #: AdamW weight decay
    weight_decay: float = 1e-4
    #: cross-entropy weights of background, effector, solid, flat
    class_weights: tuple[float, float, float, float] = (1.0, 2.0, 3.0, 3.0)
    #: weight of the heatmap focal loss against the class loss
    heatmap_weight: float = 1.0
    #: probability of a hue rotation of the whole image (colour is read from pixels, never learned as an id)
    p_hue: float = 0.5
    #: probability of a horizontal flip (image and targets)
    p_flip: float = 0.5
    #: wall-clock budget, s: training stops there and keeps the last checkpoint
    time_budget_s: float = 345.0
    #: torch threads
    threads: int = 2
    #: seed of initialisation and batch order
    seed: int = 0

    def __post_init__(self) -> None:
        _check(isinstance(self.steps, int) and self.steps >= 1, "SegmenterTrainConfig.steps", self.steps, ">= 1")
        _check(
            isinstance(self.batch_size, int) and self.batch_size >= 1,
            "SegmenterTrainConfig.batch_size",
            self.batch_size,
            ">= 1",
        )
        _check(0.0 < float(self.lr) < 1.0, "SegmenterTrainConfig.lr", self.lr, "in (0, 1)")
        _check(
            len(self.class_weights) == len(CLASSES) and all(w > 0 for w in self.class_weights),
            "SegmenterTrainConfig.class_weights",
            self.class_weights,
            f"{len(CLASSES)} positive weights",
        )
        for name in ("p_hue", "p_flip"):
            v = getattr(self, name)
            _check(0.0 <= float(v) <= 1.0, f"SegmenterTrainConfig.{name}", v, "in [0, 1]")
        _check(float(self.time_budget_s) > 0, "SegmenterTrainConfig.time_budget_s", self.time_budget_s, "> 0")
        _check(
            isinstance(self.threads, int) and self.threads >= 1, "SegmenterTrainConfig.threads", self.threads, ">= 1"
        )


#: named training presets (``vivla train segmenter --preset NAME``)
TRAIN_PRESETS: dict[str, dict] = {
    "shipped": {},
    "smoke": {"steps": 20, "batch_size": 8, "warmup_steps": 2, "time_budget_s": 120.0},
}


@dataclass
class TokenConfig:
    """Turning one frame's network outputs into tokens (``models.perception.tokens``)."""

    #: a centre heatmap peak above this starts an object instance
    peak_threshold: float = 0.3
    #: the tip heatmap's maximum must exceed this for an effector token
    tip_threshold: float = 0.2
    #: an object touches the effector when the touched-centre heatmap at its centre exceeds this
    touch_threshold: float = 0.3
    #: pixels farther than this from every peak of their class are left unassigned, px
    assign_radius_px: float = 14.0
    #: an instance with fewer mask pixels is dropped
    min_area_px: int = 6
    #: an effector mask with fewer pixels means "no effector in view"
    min_effector_px: int = 15
    #: metres from a solid's visible surface to its centre along the viewing ray (depth path)
    solid_depth_offset_m: float = 0.02
    #: assumed centre height of a solid above the table for the table-plane path, m
    solid_centre_height_m: float = 0.02
    #: table top z in panda_link0, m
    table_z: float = 0.0

    def __post_init__(self) -> None:
        for name in ("peak_threshold", "tip_threshold", "touch_threshold"):
            v = getattr(self, name)
            _check(0.0 < float(v) < 1.0, f"TokenConfig.{name}", v, "in (0, 1)")
        _check(float(self.assign_radius_px) > 0, "TokenConfig.assign_radius_px", self.assign_radius_px, "> 0")
        _check(int(self.min_area_px) >= 1, "TokenConfig.min_area_px", self.min_area_px, ">= 1")


@dataclass
class FlowConfig:
    """A video -> ``SemanticFlow`` (``models.perception.flow``)."""

    #: token extraction settings
    tokens: TokenConfig = field(default_factory=TokenConfig)
    #: association cost: Lab colour distance is divided by this
    colour_scale: float = 12.0
    #: association cost: image distance (normalised coordinates) is divided by this
    position_scale: float = 0.08
    #: a detection costlier than this to every track starts a new track
    max_cost: float = 6.0
    #: gates: a detection farther than this from a track (normalised image units) or with a colour farther than
    #: this (L*a*b*) never joins it
    max_jump: float = 0.12
    max_colour_distance: float = 50.0
    #: an object moves while its image speed exceeds this (px of the perception image per frame, over 2 frames)
    motion_px_per_frame: float = 0.6
    #: a motion counts only if the object ends at least this far from where it started, px (occlusion jitter
    #: returns to where it was)
    min_displacement_px: float = 3.0
    #: tracks seen in fewer frames than this share of the video (and fewer than 3) are dropped as spurious
    min_track_share: float = 0.15
    #: frames a contact must hold (hysteresis against single-frame flicker)
    contact_hold: int = 2
    #: effector speed minima below this (normalised units per second) become "pause" keyframes
    pause_speed: float = 0.08
    #: keyframes closer than this many frames merge (contact and move events win)
    merge_frames: int = 2
    #: LK effector tracker: forward-backward threshold, px
    fb_threshold: float = 1.0
    #: an object not seen for at most this many frames whose last centre lies under the effector's mask counts as
    #: touched (a tool that covers what it touches from above, like the UR5's flange, hides the learned touch
    #: score); 0 turns this off
    occlusion_gap: int = 4
    #: ... only while the effector is slower than this (normalised units per second): passing over is no touch
    occlusion_max_speed: float = 0.05
    #: ... and only within this distance of the effector's tip (normalised units): the arm behind the tool hides
    #: objects it does not touch
    occlusion_tip_radius: float = 0.05
    #: a touch onset moves to the middle of the first still spell (effector slower than ``pause_speed``) that
    #: begins within this many frames while the touch lasts: open fingers straddle an object, stop, close on it
    #: and lift, so the contact falls inside the stop; 0 turns this off
    onset_to_pause: int = 10
    #: ... only for an object that then moves while the touch lasts (a grasp carries it); a plain touch stops at
    #: its contact, so its onset stays where the touch score rose
    onset_to_pause_carried_only: bool = True
    #: an object that starts moving while the effector is still (slower than ``pause_speed`` at that frame or the
    #: one before) was already in contact: its motion onset moves back to the start of that still spell when it
    #: began at most this many frames earlier with the tip within ``rest_tip_radius`` all along (a tool that
    #: rests against what it then pushes); 0 turns this off
    rest_before_motion: int = 8
    #: ... the tip's distance to the object's centre during that spell (normalised units)
    rest_tip_radius: float = 0.12
    #: a track unseen since an earlier frame may take a detection of its class farther than ``max_jump`` (up to
    #: this, normalised image units) that no track took, when its colour is within ``reacquire_colour_distance``:
    #: an arm that hides what it pushes shows it again where the push left it; 0 turns this off
    reacquire_jump: float = 0.4
    #: ... the colour gate of that reacquisition (L*a*b*)
    reacquire_colour_distance: float = 50.0
    #: a motion onset where a track shows again after at least this many unseen frames is dated to the frame of
    #: that spell where the effector's tip came closest to where the object was last seen (the push began out of
    #: view); 0 turns this off
    hidden_motion_onset: int = 4

    def __post_init__(self) -> None:
        if isinstance(self.tokens, dict):
            self.tokens = TokenConfig(**self.tokens)
        for name in (
            "colour_scale",
            "position_scale",
            "max_cost",
            "motion_px_per_frame",
            "min_displacement_px",
            "pause_speed",
            "occlusion_max_speed",
            "occlusion_tip_radius",
            "rest_tip_radius",
            "reacquire_colour_distance",
        ):
            v = getattr(self, name)
            _check(float(v) > 0, f"FlowConfig.{name}", v, "> 0")
        _check(int(self.contact_hold) >= 1, "FlowConfig.contact_hold", self.contact_hold, ">= 1")
        _check(int(self.merge_frames) >= 0, "FlowConfig.merge_frames", self.merge_frames, ">= 0")
        _check(
            isinstance(self.onset_to_pause_carried_only, bool),
            "FlowConfig.onset_to_pause_carried_only",
            self.onset_to_pause_carried_only,
            "a bool",
        )
        _check(float(self.reacquire_jump) >= 0, "FlowConfig.reacquire_jump", self.reacquire_jump, ">= 0")
        for name in ("occlusion_gap", "onset_to_pause", "rest_before_motion", "hidden_motion_onset"):
            v = getattr(self, name)
            _check(isinstance(v, int) and v >= 0, f"FlowConfig.{name}", v, "an int >= 0")
