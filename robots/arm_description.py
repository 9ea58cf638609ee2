"""Robot descriptions from example-robot-data, cleaned so Pinocchio and MuJoCo read the same."""

from __future__ import annotations

import functools
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass


@dataclass(frozen=True)
class ArmSpec:
    """What the testbed needs to know about one robot of example-robot-data."""

    name: str
    flange_link: str  # link the instrument is mounted on
    removed_links: tuple[str, ...]  # gripper links replaced by the instrument
    q_home_rad: tuple[float, ...]  # tool tip at (0.5, 0, 0.12) m pointing down [rad]
    effort_limit_Nm: tuple[float, ...]  # joint torque limits [N m]


ARMS: dict[str, ArmSpec] = {
    "panda": ArmSpec(
        name="panda",
        flange_link="panda_link8",
        removed_links=("panda_hand", "panda_leftfinger", "panda_rightfinger", "panda_hand_tcp"),
        q_home_rad=(0.0493, -0.1404, -0.0477, -2.229, -0.0077, 2.0887, 0.0059),
        effort_limit_Nm=(87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0),
    ),
    "ur5": ArmSpec(
        name="ur5",
        flange_link="tool0",
        removed_links=(),
        q_home_rad=(-0.2201, -1.5683, 1.568, -1.5704, -1.5708, -1.7909),
        effort_limit_Nm=(150.0, 150.0, 150.0, 28.0, 28.0, 28.0),
    ),
}


def arm_spec(name: str) -> ArmSpec:
    """The ArmSpec of a supported robot, or a KeyError naming the supported ones."""
    try:
        return ARMS[name]
    except KeyError:
        raise KeyError(f"unknown robot {name!r}; supported: {', '.join(ARMS)}") from None


@functools.cache
def _urdf_path(name: str) -> str:
    from example_robot_data.robots_loader import ROBOTS

    loader = ROBOTS[name]()  # also checks that the files are installed
    return str(loader.df_path)


@functools.cache
def clean_urdf(name: str) -> str:
    """URDF text of robot `name` with package:// resolved, COLLADA visuals and the gripper
    dropped, and a <mujoco> block that keeps every link as its own MuJoCo body."""
    spec = arm_spec(name)
    path = _urdf_path(name)
    robots_dir = os.path.normpath(os.path.join(os.path.dirname(path), "..", ".."))
    root = ET.parse(path).getroot()
    for gz in root.findall("gazebo") + root.findall("transmission"):
        root.remove(gz)
    for link in root.findall("link"):
        for vis in link.findall("visual"):
            mesh = vis.find("geometry/mesh")
            if mesh is not None and not mesh.get("filename", "").lower().endswith(".stl"):
                link.remove(vis)
    for mesh in root.iter("mesh"):
        fn = mesh.get("filename", "")
        for prefix in ("package://example-robot-data/robots", "package://"):
            if fn.startswith(prefix):
                fn = os.path.join(robots_dir, fn[len(prefix) :].lstrip("/"))
                break
        mesh.set("filename", fn)
    removed = set(spec.removed_links)
    for link in list(root.findall("link")):
        if link.get("name") in removed:
            root.remove(link)
    for joint in list(root.findall("joint")):
        child = joint.find("child")
        if child is not None and child.get("link") in removed:
            root.remove(joint)
    mj = ET.SubElement(root, "mujoco")
    ET.SubElement(
        mj,
        "compiler",
        fusestatic="false",
        discardvisual="false",
        balanceinertia="false",
        strippath="false",
    )
    return ET.tostring(root, encoding="unicode")
