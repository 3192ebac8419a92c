"""Learned perception for semantic action flow (ViSA-Flow made explicit as tokens). ROS-free.

- ``config``: the segmenter, training and token/flow configs (dataclasses, validated);
- ``camera``: pinhole geometry (projection, back-projection onto depth or the table plane);
- ``segmenter``: a tiny U-Net: classes (background, effector, solid, flat target) + heatmaps (effector tip,
  solid centres, flat centres);
- ``tokens``: one frame -> object tokens + an effector token;
- ``flow``: a video -> ``SemanticFlow`` (association, effector tracking, keyframes);
- ``hungarian``: the assignment solver the association uses;
- ``train``: the segmenter's training loop on rendered arrays; ``baseline``: the HSV threshold (bench only).
"""
