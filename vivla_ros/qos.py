"""The QoS profiles the stack's topics share (a leaf: imports nothing of ours), chosen on purpose per kind of topic.

Cameras use rclpy's ``qos_profile_sensor_data`` (best effort, keep-last 5) where they are read; what is here is for
the topics whose publishers and subscribers must agree across nodes.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

#: latched state (arm error, task success, plan, statuses' last word): reliable, transient local, the newest one,
#: so a node that starts late still gets it
LATCHED_QOS = QoSProfile(
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
    history=HistoryPolicy.KEEP_LAST,
)
#: the 1 kHz joint command stream: reliable and deep (one second of commands), so that a busy CPU delays commands
#: instead of dropping them (every dropped command is a jump for the libfranka-style checks)
COMMAND_QOS = QoSProfile(
    depth=1000,
    reliability=ReliabilityPolicy.RELIABLE,
    history=HistoryPolicy.KEEP_LAST,
    durability=DurabilityPolicy.VOLATILE,
)
