"""Build the MuJoCo scene from the same robot description Pinocchio reads.

The arm comes from the cleaned URDF (robots.arm_description); the instrument from
robots.instrument; cameras and lights from the scene configuration. The tissue's mechanics are
not MuJoCo contacts but the bonded-layer model of robots.tissue, which pushes on the instrument
through `xfrc_applied`; MuJoCo keeps the rigid base under the layer. Two models are compiled
from one description: the physics model, and a render model that adds the tissue's surface as
a visual flex mesh (fine over the work area) whose vertices the simulation moves to the
layer's deflection before each frame. The render model has the same bodies and joints, so a
physics qpos poses it.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

import mujoco
import numpy as np
import numpy.typing as npt

from robots.arm_description import arm_spec, clean_urdf
from robots.instrument import HOUSING_LENGTH_M, HOUSING_RADIUS_M, InstrumentGeometry
from robots.layer_contact import grid_cells
from robots.scene_config import FLEX_RADIUS_M, CameraConfig, SceneConfig, TissueConfig

INSTRUMENT_BODY = "instrument"
JAW_BODIES = ("jaw_left", "jaw_right")
JAW_JOINTS = ("jaw_left_hinge", "jaw_right_hinge")
TISSUE = "tissue"
TISSUE_BASE = "tissue_base"
SENSOR_SITE = "ft_sensor"
TIP_SITE = "tool_tip"
#: Render-mesh spacing outside the work area, and the work area's half width [m].
MESH_COARSE_M = 0.005
MESH_WORK_HALF_M = 0.03
# Collision groups: the instrument and tissue collide with each other and the base; the arm
# and the table are visual only (the arm never reaches the table in these tasks).
TOOL_GROUP = 2
TISSUE_GROUP = 1


@dataclass(frozen=True)
class SceneModel:
    """The compiled scene and the indices the simulation needs."""

    model: mujoco.MjModel
    render_model: mujoco.MjModel  # the same with the tissue surface mesh (visual flex)
    arm_joint_ids: np.ndarray  # (n_arm,) MuJoCo joint ids of the arm, in Pinocchio order
    arm_dof_ids: np.ndarray  # (n_arm,)
    arm_qpos_ids: np.ndarray  # (n_arm,)
    jaw_qpos_ids: np.ndarray  # (2,)
    jaw_dof_ids: np.ndarray  # (2,)
    jaw_actuator_ids: np.ndarray  # (2,)
    arm_actuator_ids: np.ndarray  # (n_arm,) motor actuators
    instrument_body_ids: np.ndarray  # bodies rigidly or by joint part of the instrument
    jaw_body_ids: np.ndarray  # (2,)
    face_cells_local: list[np.ndarray]  # per jaw (n_k, 3): tip-face cell centres, jaw frame [m]
    face_cell_half: np.ndarray  # (n, 2) half sizes of those cells [m], jaws stacked
    mesh_xy: np.ndarray  # (m, 2) rest positions of the surface mesh's vertices, tissue frame [m]
    tissue_flex_id: int  # in render_model
    xml: str


def _fmt(v: object) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(np.asarray(v, dtype=float)))


def camera_xyaxes(cam: CameraConfig) -> np.ndarray:
    """Camera x (right) and y (up) axes in world for a camera looking at `look_at_m`."""
    pos = np.asarray(cam.pos_m, dtype=float)
    fwd = np.asarray(cam.look_at_m, dtype=float) - pos
    n = np.linalg.norm(fwd)
    if n < 1e-9:
        raise ValueError(f"camera {cam.name}: look_at_m equals pos_m")
    fwd /= n
    up = np.array([0.0, 0.0, 1.0]) if abs(fwd[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
    x = np.cross(fwd, up)
    x /= np.linalg.norm(x)
    y = np.cross(x, fwd)
    return np.concatenate([x, y])


def project_point(cam: CameraConfig, point_m: npt.ArrayLike) -> tuple[float, float]:
    """Pixel (row, column) of world point `point_m` in `cam`'s image, as MuJoCo renders it.

    Pinhole with the vertical field of view `fovy_deg`, square pixels, rows counted from the
    top. The point must lie in front of the camera.

    Raises:
        ValueError: The point is behind the camera or in its plane.
    """
    pos = np.asarray(cam.pos_m, dtype=float)
    xy = camera_xyaxes(cam)
    right, up = xy[:3], xy[3:]
    fwd = np.cross(up, right)  # MuJoCo cameras look along -z, z = x cross y
    point = np.asarray(point_m, dtype=float)
    d = point - pos
    depth = float(d @ fwd)
    if depth <= 1e-9:
        raise ValueError(f"camera {cam.name}: point {point.tolist()} is not in front of it")
    f = 0.5 * cam.height / np.tan(np.radians(cam.fovy_deg) / 2.0)  # [px]
    row = 0.5 * cam.height - f * float(d @ up) / depth
    return (row, 0.5 * cam.width + f * float(d @ right) / depth)


def _arm_mjcf(name: str) -> ET.Element:
    spec = mujoco.MjSpec.from_string(clean_urdf(name))
    return ET.fromstring(spec.to_xml())


def _find_body(root: ET.Element, name: str) -> ET.Element:
    for b in root.iter("body"):
        if b.get("name") == name:
            return b
    raise KeyError(f"body {name!r} not in the arm model")


def build_scene_xml(cfg: SceneConfig) -> str:
    """The MJCF text of the whole scene."""
    spec = arm_spec(cfg.arm.name)
    root = _arm_mjcf(cfg.arm.name)
    geo = InstrumentGeometry(cfg.instrument)
    ic = cfg.instrument
    tc = cfg.tissue

    for old in root.findall("option") + root.findall("visual"):
        root.remove(old)
    # The CG solver is ~40 % faster than Newton here for the same contact forces (bench/sim.py).
    opt = ET.Element(
        "option",
        timestep=f"{cfg.timestep_s:.9g}",
        integrator="discrete",
        solver="CG",
        cone="elliptic",
        impratio="2",
    )
    root.insert(0, opt)
    max_w = max([c.width for c in cfg.cameras] + [64])
    max_h = max([c.height for c in cfg.cameras] + [64])
    vis = ET.Element("visual")
    ET.SubElement(vis, "global", offwidth=str(max_w), offheight=str(max_h))
    # Shadows and multisampling dominate CPU rendering cost (DESIGN.md): off.
    ET.SubElement(vis, "quality", shadowsize="0", offsamples="0")
    ET.SubElement(
        vis, "headlight", ambient="0.25 0.25 0.25", diffuse="0.3 0.3 0.3", specular="0.1 0.1 0.1"
    )
    root.insert(1, vis)

    asset = root.find("asset")
    if asset is None:
        asset = ET.SubElement(root, "asset")
    _add_organ_material(asset, tc)
    ET.SubElement(
        asset,
        "texture",
        name="bed_tex",
        type="2d",
        builtin="checker",
        rgb1="0.30 0.32 0.36",
        rgb2="0.26 0.28 0.31",
        width="256",
        height="256",
    )
    ET.SubElement(asset, "material", name="bed", texture="bed_tex", texrepeat="8 8", specular="0.1")
    ET.SubElement(
        asset,
        "material",
        name="steel",
        rgba="0.72 0.74 0.78 1",
        specular="1",
        shininess="0.9",
        reflectance="0.2",
    )
    ET.SubElement(
        asset, "material", name="jaw_steel", rgba="0.55 0.57 0.6 1", specular="1", shininess="0.9"
    )
    ET.SubElement(asset, "material", name="housing", rgba="0.15 0.15 0.17 1", specular="0.3")

    # Arm links are visual only (no collisions); the instrument is mounted at the flange.
    for g_el in root.iter("geom"):
        g_el.set("contype", "0")
        g_el.set("conaffinity", "0")
    worldbody = root.find("worldbody")
    assert worldbody is not None
    arm_root = worldbody.find("body")
    assert arm_root is not None
    arm_root.set("pos", _fmt(cfg.arm.base_pos_m))
    flange = _find_body(root, spec.flange_link)

    inst_in = geo.body_inertia()
    inst = ET.SubElement(flange, "body", name=INSTRUMENT_BODY)
    ET.SubElement(
        inst,
        "inertial",
        pos=_fmt(inst_in.com_m),
        mass=f"{inst_in.mass_kg:.9g}",
        fullinertia=_fmt(inst_in.inertia_kgm2[[0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]]),
    )
    ET.SubElement(inst, "site", name=SENSOR_SITE, pos="0 0 0", size="0.005")
    ET.SubElement(
        inst,
        "geom",
        name="housing",
        type="cylinder",
        mass="0",
        fromto=_fmt([0, 0, 0, 0, 0, HOUSING_LENGTH_M]),
        size=f"{HOUSING_RADIUS_M}",
        material="housing",
        contype="0",
        conaffinity="0",
    )
    ET.SubElement(
        inst,
        "geom",
        name="shaft",
        type="capsule",
        mass="0",
        fromto=_fmt([0, 0, HOUSING_LENGTH_M, 0, 0, geo.jaw_base_m - ic.shaft_radius_m]),
        size=f"{ic.shaft_radius_m}",
        material="steel",
        contype=str(TOOL_GROUP),
        conaffinity=str(TISSUE_GROUP),
        friction=f"{tc.friction} 0.005 0.0001",
    )
    ET.SubElement(inst, "site", name=TIP_SITE, pos=_fmt([0, 0, geo.tip_m]), size="0.002")
    jaw = geo.jaw_inertia_local()
    half = geo.jaw_half_size_m
    for side, (name, jname, off) in enumerate(
        zip(JAW_BODIES, JAW_JOINTS, geo.jaw_offsets_m(), strict=True)
    ):
        jb = ET.SubElement(inst, "body", name=name, pos=_fmt(off))
        ET.SubElement(
            jb,
            "inertial",
            pos=_fmt(jaw.com_m),
            mass=f"{jaw.mass_kg:.9g}",
            diaginertia=_fmt(np.diag(jaw.inertia_kgm2)),
        )
        sign = 1.0 if side == 0 else -1.0
        # Positive angle opens both jaws (away from the shaft axis, along +-y).
        ET.SubElement(
            jb,
            "joint",
            name=jname,
            type="hinge",
            axis=_fmt([-sign, 0, 0]),
            range=f"0 {ic.jaw_open_rad:.6g}",
            damping="0.002",
            armature="1e-5",
        )
        ET.SubElement(
            jb,
            "geom",
            name=f"{name}_geom",
            type="box",
            mass="0",
            pos=_fmt([0, 0, half[2]]),
            size=_fmt(half),
            material="jaw_steel",
            contype=str(TOOL_GROUP),
            conaffinity=str(TISSUE_GROUP),
            friction=f"{tc.friction} 0.005 0.0001",
        )

    # Table, rigid base of the tissue, and the tissue shell.
    yaw = tc.yaw_rad
    quat = _fmt([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
    surf = np.asarray(tc.pos_m, dtype=float)
    sx, sy = tc.size_m
    base_top = surf[2] - tc.thickness_m
    ET.SubElement(
        worldbody,
        "geom",
        name="table",
        type="plane",
        size="1.5 1.5 0.05",
        pos=_fmt([surf[0], surf[1], min(0.0, base_top - 0.02)]),
        material="bed",
        contype="0",
        conaffinity="0",
    )
    ET.SubElement(
        worldbody,
        "geom",
        name=TISSUE_BASE,
        type="box",
        quat=quat,
        size=_fmt([0.5 * sx + 0.01, 0.5 * sy + 0.01, 0.01]),
        pos=_fmt([surf[0], surf[1], base_top - 0.01]),
        material="organ",
        rgba="0.6 0.5 0.5 1",
        contype=str(TISSUE_GROUP),
        conaffinity=str(TOOL_GROUP),
    )
    for light in cfg.lights:
        ET.SubElement(
            worldbody,
            "light",
            pos=_fmt(light.pos_m),
            dir=_fmt(light.dir),
            diffuse=_fmt([light.diffuse] * 3),
            specular=_fmt([light.specular] * 3),
            directional="false",
            castshadow="false",
        )
    for cam in cfg.cameras:
        ET.SubElement(
            worldbody,
            "camera",
            name=cam.name,
            pos=_fmt(cam.pos_m),
            xyaxes=_fmt(camera_xyaxes(cam)),
            fovy=f"{cam.fovy_deg:.6g}",
        )

    actuator = root.find("actuator")
    if actuator is None:
        actuator = ET.SubElement(root, "actuator")
    for jname in JAW_JOINTS:
        ET.SubElement(
            actuator,
            "position",
            name=f"{jname}_act",
            joint=jname,
            kp="0.5",
            kv="0.01",
            ctrlrange=f"0 {ic.jaw_open_rad:.6g}",
            forcerange="-0.3 0.3",
        )
    return ET.tostring(root, encoding="unicode")


def _organ_look(tc: TissueConfig) -> tuple[dict[str, str], dict[str, str]]:
    """Attributes of the tissue's texture and material for `tc.texture`."""
    r, g, b = tc.color_rgb
    if tc.texture == "grid":
        # One texture tile is one grid cell with a dark line along two of its edges; the
        # shell's texture coordinates span the whole sheet once, so the repeat is size/spacing.
        texture = {
            "builtin": "flat",
            "rgb1": _fmt([r, g, b]),
            "mark": "edge",
            "markrgb": _fmt([0.3 * r, 0.3 * g, 0.3 * b]),
            "width": "64",
            "height": "64",
        }
        repeat = _fmt([s / tc.grid_spacing_m for s in tc.size_m])
        return texture, {"texrepeat": repeat, "specular": "0.3", "shininess": "0.5"}
    texture = {
        "builtin": "gradient",
        "rgb1": _fmt([r, g, b]),
        "rgb2": _fmt([0.55 * r, 0.5 * g, 0.5 * b]),
        "mark": "random",
        "random": "0.08",
        "markrgb": _fmt([min(1.0, r + 0.2), g + 0.1, b + 0.1]),
        "width": "256",
        "height": "256",
    }
    material = {"texrepeat": "3 3", "specular": "0.9", "shininess": "0.8", "reflectance": "0.05"}
    return texture, material


def _add_organ_material(asset: ET.Element, tc: TissueConfig) -> None:
    """The tissue's texture and material ("organ"), as `tc.texture` says."""
    texture, material = _organ_look(tc)
    ET.SubElement(asset, "texture", {"name": "organ_tex", "type": "2d", **texture})
    ET.SubElement(
        asset, "material", {"name": "organ", "texture": "organ_tex", "rgba": "1 1 1 1", **material}
    )


def _copy_arm_inertias(model: mujoco.MjModel, robot: str) -> None:
    """Restore full-precision link inertias: the MJCF text round trip keeps 6 digits."""
    urdf_model = mujoco.MjSpec.from_string(clean_urdf(robot)).compile()
    for b in range(1, urdf_model.nbody):
        name = urdf_model.body(b).name
        target = model.body(name).id
        model.body_mass[target] = urdf_model.body_mass[b]
        model.body_ipos[target] = urdf_model.body_ipos[b]
        model.body_iquat[target] = urdf_model.body_iquat[b]
        model.body_inertia[target] = urdf_model.body_inertia[b]
    mujoco.mj_setConst(model, mujoco.MjData(model))


def mesh_axis(half_m: float, fine_m: float) -> np.ndarray:
    """Vertex coordinates [m] along one side of the surface mesh: `fine_m` over the central
    work area (+-MESH_WORK_HALF_M), MESH_COARSE_M beyond, out to +-half_m."""
    work = min(MESH_WORK_HALF_M, half_m)
    fine = np.linspace(-work, work, int(np.ceil(2.0 * work / fine_m - 1e-9)) + 1)
    if half_m - work < 1e-9:
        return fine
    n_out = int(np.ceil((half_m - work) / MESH_COARSE_M - 1e-9))
    out = np.linspace(work, half_m, n_out + 1)[1:]
    return np.concatenate([-out[::-1], fine, out])


def tissue_mesh(tc: TissueConfig) -> tuple[np.ndarray, np.ndarray]:
    """Rest vertex positions (m, 2) in the tissue frame and triangles (k, 3) of its surface."""
    xs = mesh_axis(0.5 * tc.size_m[0], tc.mesh_spacing_m)
    ys = mesh_axis(0.5 * tc.size_m[1], tc.mesh_spacing_m)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    nx, ny = len(xs), len(ys)
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    v00 = (i * ny + j).ravel()
    v10, v01, v11 = v00 + ny, v00 + 1, v00 + ny + 1
    tri = np.concatenate([np.column_stack([v00, v10, v11]), np.column_stack([v00, v11, v01])])
    return xy, tri


def tissue_to_world(tc: TissueConfig, xyz: np.ndarray) -> np.ndarray:
    """Points (m, 3) from the tissue frame (surface centre, yawed) to world [m]."""
    c, s = np.cos(tc.yaw_rad), np.sin(tc.yaw_rad)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return np.asarray(tc.pos_m, dtype=float) + xyz @ rot.T


def _render_xml(xml: str, tc: TissueConfig) -> tuple[str, np.ndarray]:
    """The scene's MJCF with the tissue surface as a visual flex mesh, and its rest xy."""
    root = ET.fromstring(xml)
    xy, tri = tissue_mesh(tc)
    world = tissue_to_world(tc, np.column_stack([xy, np.full(len(xy), -FLEX_RADIUS_M)]))
    sx, sy = tc.size_m
    uv = np.column_stack([xy[:, 0] / sx + 0.5, xy[:, 1] / sy + 0.5])
    deformable = ET.SubElement(root, "deformable")
    flex = ET.SubElement(
        deformable,
        "flex",
        name=TISSUE,
        dim="2",
        body="world",
        radius=f"{FLEX_RADIUS_M}",
        vertex=_fmt(world),
        element=" ".join(str(int(k)) for k in tri.ravel()),
        texcoord=_fmt(uv),
        material="organ",
    )
    ET.SubElement(flex, "contact", contype="0", conaffinity="0", selfcollide="none")
    ET.SubElement(flex, "edge", stiffness="0", damping="0")
    return ET.tostring(root, encoding="unicode"), xy


def face_cells(cfg: SceneConfig) -> tuple[list[np.ndarray], np.ndarray]:
    """Boundary-element cells on each jaw's tip face, in the jaw's frame, and their half sizes.

    Each jaw's face is the end of its box (JAW_HALF_WIDTH_M x JAW_HALF_THICK_M half sizes),
    divided into cells of about `tissue.contact_cell_m`; together the closed jaws' faces form
    the grasper's 5.0 x 4.8 mm tip.
    """
    half = InstrumentGeometry(cfg.instrument).jaw_half_size_m
    cell = cfg.tissue.contact_cell_m
    nx = max(1, int(round(2.0 * half[0] / cell)))
    ny = max(1, int(round(2.0 * half[1] / cell)))
    xy, hh = grid_cells(float(half[0]), float(half[1]), nx, ny)
    local = np.column_stack([xy, np.full(len(xy), 2.0 * half[2])])
    return [local, local.copy()], np.concatenate([hh, hh])


def build_scene(cfg: SceneConfig, seed: int = 0) -> SceneModel:
    """Compile the scene and apply what MJCF cannot say: the arm's motors, friction and the
    model mismatch of the true arm; and the render model beside it.

    Args:
        cfg: Scene configuration.
        seed: Seed of the (deterministic) link-mass mismatch pattern.
    """
    xml = build_scene_xml(cfg)
    spec = mujoco.MjSpec.from_string(xml)
    arm = arm_spec(cfg.arm.name)
    arm_joint_names = [j.name for j in spec.joints if j.name and j.name not in JAW_JOINTS]
    for jn, lim in zip(arm_joint_names, arm.effort_limit_Nm, strict=True):
        act = spec.add_actuator()
        act.name = f"{jn}_motor"
        act.target = jn
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.gainprm[0] = 1.0
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.ctrlrange = np.array([-lim, lim])
    model = spec.compile()
    _copy_arm_inertias(model, cfg.arm.name)
    render_xml, mesh_xy = _render_xml(xml, cfg.tissue)
    render_model = mujoco.MjModel.from_xml_string(render_xml)

    arm_joint_ids = np.array([model.joint(n).id for n in arm_joint_names])
    # The true arm differs from the model: friction, damping, link masses.
    for j in arm_joint_ids:
        dof = model.jnt_dofadr[j]
        model.dof_frictionloss[dof] = cfg.arm.joint_friction_Nm
        model.dof_damping[dof] += cfg.arm.joint_damping_Nms
    if cfg.arm.mass_mismatch > 0:
        rng = np.random.default_rng(seed)
        for j in arm_joint_ids:
            b = model.jnt_bodyid[j]
            scale = 1.0 + cfg.arm.mass_mismatch * rng.uniform(-1.0, 1.0)
            model.body_mass[b] *= scale
            model.body_inertia[b] *= scale
    jaw_bodies = [model.body(n).id for n in JAW_BODIES]
    inst_bodies = [model.body(INSTRUMENT_BODY).id] + jaw_bodies
    cells_local, cell_half = face_cells(cfg)
    return SceneModel(
        model=model,
        render_model=render_model,
        arm_joint_ids=arm_joint_ids,
        arm_dof_ids=np.array([model.jnt_dofadr[j] for j in arm_joint_ids]),
        arm_qpos_ids=np.array([model.jnt_qposadr[j] for j in arm_joint_ids]),
        jaw_qpos_ids=np.array([model.jnt_qposadr[model.joint(n).id] for n in JAW_JOINTS]),
        jaw_dof_ids=np.array([model.jnt_dofadr[model.joint(n).id] for n in JAW_JOINTS]),
        jaw_actuator_ids=np.array([model.actuator(f"{n}_act").id for n in JAW_JOINTS]),
        arm_actuator_ids=np.array([model.actuator(f"{n}_motor").id for n in arm_joint_names]),
        instrument_body_ids=np.array(inst_bodies),
        jaw_body_ids=np.array(jaw_bodies),
        face_cells_local=cells_local,
        face_cell_half=cell_half,
        mesh_xy=mesh_xy,
        tissue_flex_id=mujoco.mj_name2id(render_model, mujoco.mjtObj.mjOBJ_FLEX, TISSUE),
        xml=xml,
    )
