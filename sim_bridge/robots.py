"""Robot descriptions from the ``example-robot-data`` wheel: one source of truth for kinematics.

MuJoCo compiles these URDFs directly once ``package://`` mesh URIs are rewritten to files and DAE
visuals are pointed at the STL collision meshes (MuJoCo reads no DAE). Pinocchio loads the same file.
Pure Python: imports neither torch nor rclpy.
"""

from __future__ import annotations

import re
import site
import sys
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path


@dataclass(frozen=True)
class RobotSpec:
    """Where an embodiment's URDF lies inside example-robot-data, and what it is."""

    #: directory under ``robots/``
    package_dir: str
    #: URDF path relative to ``package_dir``
    urdf: str
    #: "arm" (fixed base), or "hand" (a floating hand, stand-in for a human)
    kind: str
    #: frame used as the end effector / grasp point
    ee_frame: str


ROBOTS: dict[str, RobotSpec] = {
    "panda": RobotSpec("panda_description", "urdf/panda.urdf", "arm", "panda_hand_tcp"),
    "ur5": RobotSpec("ur_description", "urdf/ur5_robot.urdf", "arm", "tool0"),
    "allegro_hand": RobotSpec("allegro_hand_description", "urdf/allegro_right_hand.urdf", "hand", "base_link"),
}


@lru_cache(maxsize=1)
def example_robot_data_root() -> Path:
    """``<prefix>/share/example-robot-data`` of the installed wheel (cmeel prefix)."""
    candidates = [Path(p) for p in site.getsitepackages() + [site.getusersitepackages()]] + [
        Path(p) for p in sys.path if p
    ]
    for base in candidates:
        root = base / "cmeel.prefix" / "share" / "example-robot-data"
        if (root / "robots").is_dir():
            return root
    for base in (Path("/opt/openrobots/share/example-robot-data"), Path("/usr/share/example-robot-data")):
        if (base / "robots").is_dir():
            return base
    raise FileNotFoundError("example-robot-data not found: install the 'example-robot-data' wheel (requirements.txt)")


def robot_spec(name: str) -> RobotSpec:
    try:
        return ROBOTS[name]
    except KeyError:
        raise ValueError(f"unknown embodiment {name!r}; known: {sorted(ROBOTS)}") from None


def urdf_path(name: str = "panda") -> Path:
    """Absolute path of the embodiment's URDF (the file Pinocchio loads)."""
    spec = robot_spec(name)
    path = example_robot_data_root() / "robots" / spec.package_dir / spec.urdf
    if not path.is_file():
        raise FileNotFoundError(f"URDF for {name!r} not found at {path}")
    return path


def package_dirs() -> list[str]:
    """Package search paths for Pinocchio's URDF loader (resolves ``package://example-robot-data``)."""
    return [str(example_robot_data_root().parent)]


def mujoco_urdf_text(name: str = "panda") -> str:
    """The URDF with mesh URIs rewritten to absolute STL files, ready for ``mujoco.MjModel.from_xml_string``.

    Visual DAE meshes are replaced by the collision STL of the same link where one exists, and dropped
    otherwise (MuJoCo cannot read DAE).
    """
    path = urdf_path(name)
    text = path.read_text()
    # .../share, so package://example-robot-data/... -> share/example-robot-data/...
    root = example_robot_data_root().parent

    def resolve(uri: str) -> str:
        if uri.startswith("package://"):
            return str(root / uri[len("package://") :])
        p = Path(uri)
        return str(p if p.is_absolute() else (path.parent / p).resolve())

    def fix_mesh(m: re.Match) -> str:
        uri = resolve(m.group(2))
        if uri.lower().endswith(".dae"):
            stl = uri.replace("/visual/", "/collision/")[:-4] + ".stl"
            if not Path(stl).is_file():
                return m.group(0).replace(m.group(2), "__DROP__")
            uri = stl
        return f'{m.group(1)}"{uri}"'

    text = re.sub(r'(<mesh\s+filename=)"([^"]+)"', fix_mesh, text)
    # drop <visual> blocks whose mesh could not be converted
    text = re.sub(r"<visual>(?:(?!</visual>).)*__DROP__(?:(?!</visual>).)*</visual>", "", text, flags=re.S)
    return text
