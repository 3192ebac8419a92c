# vivla_ingest: its parameters and defaults (generated from the node's ParamTable; use with
#   vivla node ... --ros-args --params-file config/vivla_ingest.yaml)
vivla_ingest:
  ros__parameters:
    # policy frame rate the demo is resampled to (Hz)
    fps: 10.0
    # policy image height (px)
    height: 128
    # policy image width (px)
    width: 128
    # stretch (whole frame) or crop (centre crop to the aspect ratio first) (one of stretch, crop)
    resize_mode: "stretch"
    # bound on frames held while a demo is assembled
    max_frames: 600
    # bound on bytes of frames held while a demo is assembled
    max_bytes: 67108864
    # a demo whose stamps span more than this is refused (s)
    max_duration_s: 120.0
    # bound on frames of the processed demo
    max_output_frames: 256
    # a demo with fewer accepted frames is refused
    min_frames: 2
    # too many frames: subsample (uniform, bounded memory) or refuse (one of subsample, refuse)
    overflow: "subsample"
    # a frame whose stamp is not after the previous: drop_frame or refuse_demo (one of drop_frame, refuse_demo)
    on_non_monotonic: "drop_frame"
    # frames with a larger width or height are refused (px)
    max_image_side: 4096
    # CompressedImage payloads larger than this are refused (bytes) [1, None]
    max_compressed_bytes: 33554432
    # a demo ends after this long without frames (s; 0 disables) [0.0, 1000000.0]
    end_gap_s: 2.0
    # after 'end', frames arriving within this time still belong to the demo (s) [0.0, 1000000.0]
    end_settle_s: 0.2
    # frames outside a demo are refused instead of starting one
    require_start: false
    # preprocessing stage: visaflow or identity (one of visaflow, identity)
    preprocess: "visaflow"
    # demo encoding: tokens (SemanticFlow from the learned segmenter, plus the image path) or image (the /demo/processed frames only) (one of tokens, image) (read at start only)
    encoder: "tokens"
    # segmenter checkpoint folder of the token encoder (empty: models/checkpoints/segmenter) (read at start only)
    segmenter: ""
    # video file or rosbag2 to load as the demo (set at run time to load)
    demo_file: ""
    # image topic read from a rosbag2 demo file
    bag_topic: "/demo/video"
    # frame rate for a video file's stamps (0: the container's rate) [0.0, 1000000.0]
    file_fps: 0.0
    # when set, demo files must lie inside this folder
    allowed_root: ""
    # demo files larger than this are refused (bytes)
    max_file_bytes: 2147483648
    # demo files with more frames than this are refused
    max_file_frames: 100000
    # how long /demo/load waits for the result before answering (s) [0.0, 1000000.0]
    load_timeout_s: 120.0
    # QoS reliability of the frame subscriptions: reliable or best_effort (one of reliable, best_effort) (read at start only)
    video_reliability: "reliable"
    # QoS history depth of the frame subscriptions [1, 100000] (read at start only)
    video_depth: 100
    # bound on messages waiting for the assembler thread (oldest frame dropped) [1, 1000000] (read at start only)
    queue_size: 256
    # bound on bytes of frames waiting for the assembler thread [1, None] (read at start only)
    queue_max_bytes: 268435456
