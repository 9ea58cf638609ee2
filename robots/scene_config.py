"""Configuration of the slave scene: arm, instrument, tissue, cameras, lights, sensor."""

from __future__ import annotations

from dataclasses import dataclass

from robots.config import field

ROBOT_NAMES = ("panda", "ur5")
FLEX_RADIUS_M = 0.0002  # half thickness of the rendered tissue surface (visual only) [m]
TISSUE_TEXTURES = ("blotch", "grid")


@dataclass
class ArmConfig:
    """The slave arm and how far its true dynamics differ from the model.

    The true (MuJoCo) arm has joint friction and link masses off by up to +-mass_mismatch
    (a seeded pattern); the controller and the momentum observer use the nominal Pinocchio
    model, as on a real robot.
    """

    name: str = field("panda", choices=ROBOT_NAMES)  # example-robot-data robot
    base_pos_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # arm base in world [m]
    q_home_rad: list[float] | None = None  # start configuration [rad]; None: per-robot default
    joint_friction_Nm: float = field(0.1, min=0.0)  # Coulomb friction per joint (true arm) [N m]
    joint_damping_Nms: float = field(0.05, min=0.0)  # viscous friction per joint (true arm) [N m s]
    mass_mismatch: float = field(0.03, min=0.0, max=0.5)  # link-mass error of the true arm, +- [-]


@dataclass
class InstrumentConfig:
    """The surgical instrument mounted at the flange behind a 6-axis F/T sensor."""

    shaft_length_m: float = field(0.30, gt=0.05, max=0.6)  # sensor origin to jaw base [m]
    shaft_radius_m: float = field(0.004, gt=0.0, max=0.02)  # 8 mm diameter by default [m]
    jaw_length_m: float = field(0.012, gt=0.0, max=0.05)  # each jaw [m]
    mass_kg: float = field(0.15, gt=0.0, max=2.0)  # sensor-side housing + shaft [kg]
    jaw_mass_kg: float = field(0.002, gt=0.0, max=0.1)  # each jaw [kg]
    jaw_open_rad: float = field(0.5, gt=0.0, max=1.2)  # opening angle of each jaw when open [rad]
    # force squeezing grasped tissue between the jaws; the grip holds 2 mu times it [N]
    grip_force_N: float = field(5.0, gt=0.0, max=50.0)


@dataclass
class TissueConfig:
    """Soft tissue: an elastic layer of `thickness_m` bonded to a rigid base (robots.tissue).

    Its parameters mean what they say: the force of a rigid indenter follows the bonded-layer
    contact mechanics of E, nu and h (docs/physics.md, tests/robots/test_contact_mechanics.py).
    The defaults are a silicone phantom like the paper's (Smooth-On Ecoflex 00-30) near the
    soft end of its published moduli; docs/physics.md cites the values.
    """

    size_m: tuple[float, float] = (0.10, 0.10)  # extent in x, y [m]
    thickness_m: float = field(0.02, gt=0.002, max=0.2)  # layer thickness above the base [m]
    youngs_modulus_Pa: float = field(3.0e4, gt=0.0, max=1.0e7)  # [Pa]
    poisson_ratio: float = field(0.49, min=0.0, max=0.49)  # [-]
    # Kelvin-Voigt retardation time: stress = E (strain + tau d(strain)/dt) [s]
    retardation_time_s: float = field(0.02, min=0.0, max=1.0)
    pos_m: tuple[float, float, float] = (0.5, 0.0, 0.1)  # centre of the tissue surface at rest [m]
    yaw_rad: float = 0.0  # rotation about world z [rad]
    friction: float = field(0.6, min=0.0, max=3.0)  # tool-tissue Coulomb friction mu [-]
    # side of the boundary-element cells on the jaws' face (docs/physics.md, refinement) [m]
    contact_cell_m: float = field(0.0005, gt=0.0, max=0.0025)
    # render-mesh spacing over the central work area (+-30 mm), 5 mm beyond [m]
    mesh_spacing_m: float = field(0.0015, min=0.0005, max=0.01)
    color_rgb: tuple[float, float, float] = (0.72, 0.26, 0.24)  # base albedo of the organ [-]
    # look of the surface: "blotch", soft random blotches (recipe v3), or "grid", dark lines
    # every grid_spacing_m, which bend where the tool indents the surface (docs/dataset.md)
    texture: str = field("grid", choices=TISSUE_TEXTURES)
    grid_spacing_m: float = field(0.01, min=0.002, max=0.05)  # line spacing of "grid" [m]

    def validate(self) -> None:
        if min(self.size_m) <= 0.0:
            raise ValueError(f"size_m must be positive, got {self.size_m}")


@dataclass
class CameraConfig:
    """A pinhole camera looking at a point."""

    name: str = "cam0"
    pos_m: tuple[float, float, float] = (0.75, 0.0, 0.32)  # [m]
    look_at_m: tuple[float, float, float] = (0.5, 0.0, 0.1)  # [m]
    fovy_deg: float = field(45.0, gt=1.0, max=170.0)  # vertical field of view [deg]
    width: int = field(320, min=1, max=4096)  # [px]
    height: int = field(240, min=1, max=4096)  # [px]
    fps: float = field(50.0, gt=0.0, max=1000.0)  # frames per second [Hz]

    def validate(self) -> None:
        gap = sum((a - b) ** 2 for a, b in zip(self.look_at_m, self.pos_m, strict=True)) ** 0.5
        if gap < 1e-6:
            raise ValueError(f"camera {self.name}: look_at_m must differ from pos_m")


@dataclass
class LightConfig:
    """A directional or spot light."""

    pos_m: tuple[float, float, float] = (0.5, 0.3, 0.8)  # [m]
    dir: tuple[float, float, float] = (0.0, -0.3, -1.0)  # direction [-]
    diffuse: float = field(0.7, min=0.0, max=2.0)  # intensity [-]
    specular: float = field(0.4, min=0.0, max=2.0)  # [-]

    def validate(self) -> None:
        if not any(self.dir):
            raise ValueError("dir must not be zero (MuJoCo needs a direction)")


@dataclass
class SensorConfig:
    """The 6-axis F/T sensor between flange and instrument."""

    force_noise_std_N: float = field(0.0, min=0.0)  # white noise on each force axis [N]
    torque_noise_std_Nm: float = field(0.0, min=0.0)  # white noise on each torque axis [N m]


@dataclass
class SceneConfig:
    """Everything the slave scene needs."""

    # physics step [s]; above 0.002 s the tool chatters on the tissue (teleop.scenario)
    timestep_s: float = field(0.001, gt=0.0, max=0.002)
    arm: ArmConfig = field(default_factory=ArmConfig)
    instrument: InstrumentConfig = field(default_factory=InstrumentConfig)
    tissue: TissueConfig = field(default_factory=TissueConfig)
    cameras: list[CameraConfig] = field(default_factory=lambda: [CameraConfig()])
    lights: list[LightConfig] = field(default_factory=lambda: [LightConfig()])
    sensor: SensorConfig = field(default_factory=SensorConfig)

    def validate(self) -> None:
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"camera names must be unique, got {names}")
