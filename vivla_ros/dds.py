"""The DDS settings every process of the stack starts with (a leaf: imports nothing of ours, nor rclpy).

Fast DDS reads ``FASTRTPS_DEFAULT_PROFILES_FILE`` when a process creates its first participant, so
:func:`use_profiles` must run before ``rclpy.init``: ``vivla`` (every command), ``Stack.start`` and the children
it spawns call it. A caller who set the variable (their own profile) keeps it.
"""

from __future__ import annotations

import os
from pathlib import Path

#: the variable Fast DDS 2.x (ROS 2 Jazzy) reads its default XML profiles from
PROFILES_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"
#: the stack's profile: reliable writers heartbeat every 100 ms instead of 3 s (a lost sample comes ~0.1 s late)
PROFILES_FILE = Path(__file__).with_name("fastdds_profiles.xml")


def use_profiles(env: dict | None = None) -> str:
    """Point ``env`` (default ``os.environ``) at :data:`PROFILES_FILE` unless it names a profile already; returns
    the file in effect."""
    env = os.environ if env is None else env
    return env.setdefault(PROFILES_ENV, str(PROFILES_FILE))
