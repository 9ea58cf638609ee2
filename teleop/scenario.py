"""Scenario files: one TOML file names everything a run needs.

Tables: arm, instrument, tissue, [[cameras]], [[lights]], sensor, master, operator, [[task]],
scaling, smoothing, controller, feedback, estimator, clock, record. Unknown keys and
out-of-range values are refused with the file, the key and the reason.
"""

from __future__ import annotations

import copy
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from robots.config import ConfigError, dumps_toml, field, from_dict, to_dict
from robots.impedance_controller import ImpedanceGains
from robots.scene_config import (
    ArmConfig,
    CameraConfig,
    InstrumentConfig,
    LightConfig,
    SceneConfig,
    SensorConfig,
    TissueConfig,
)
from teleop.clocks import ClockConfig
from teleop.feedback import FeedbackConfig
from teleop.master_device import MasterDeviceConfig
from teleop.motion_scaling import MotionScalingConfig
from teleop.operator import OperatorConfig, Task
from teleop.smoothing import SmoothingConfig


@dataclass
class EstimatorSelection:
    """Which estimator gives the feedback, and where it runs."""

    name: str = "oracle"  # a registered estimator (`estimator list`)
    model: str = ""  # model file for learned estimators (safetensors + JSON)
    options: dict[str, Any] = field(default_factory=dict)  # extra keyword options
    endpoint: str = ""  # connect to a running service here instead of spawning one
    camera: int = field(0, min=0)  # which camera's frames the estimator sees


@dataclass
class Range:
    """A closed interval for randomization, [lo, hi]."""

    lo: float = 0.0
    hi: float = 0.0

    def validate(self) -> None:
        if self.hi < self.lo:
            raise ValueError(f"hi ({self.hi}) must not be below lo ({self.lo})")


@dataclass
class RecordConfig:
    """Randomization of recorded training episodes (teleop record)."""

    youngs_modulus_Pa: Range = field(default_factory=lambda: Range(3.0e3, 6.0e3))
    thickness_m: Range = field(default_factory=lambda: Range(0.015, 0.025))
    tissue_offset_m: Range = field(default_factory=lambda: Range(-0.01, 0.01))  # x, y shift
    tissue_yaw_rad: Range = field(default_factory=lambda: Range(-0.3, 0.3))
    camera_jitter_m: Range = field(default_factory=lambda: Range(0.0, 0.02))  # position noise
    light_scale: Range = field(default_factory=lambda: Range(0.7, 1.2))
    depth_scale: Range = field(default_factory=lambda: Range(0.6, 1.3))  # press depth / pull
    path_offset_m: Range = field(default_factory=lambda: Range(-0.012, 0.012))  # contact point
    speed_scale: Range = field(default_factory=lambda: Range(0.8, 1.25))  # task durations
    task: str = field("", choices=("", "push", "pull"))  # label; "" takes the scenario name


@dataclass
class Scenario:
    """A complete, validated run description."""

    name: str = "unnamed"
    description: str = ""
    duration_s: float = field(0.0, min=0.0)  # 0: the task's length plus 0.5 s
    seed: int = 0
    timestep_s: float = field(0.001, gt=0.0, max=0.01)  # physics and haptic tick [s]
    arm: ArmConfig = field(default_factory=ArmConfig)
    instrument: InstrumentConfig = field(default_factory=InstrumentConfig)
    tissue: TissueConfig = field(default_factory=TissueConfig)
    cameras: list[CameraConfig] = field(default_factory=lambda: [CameraConfig()])
    lights: list[LightConfig] = field(default_factory=lambda: [LightConfig()])
    sensor: SensorConfig = field(default_factory=SensorConfig)
    master: MasterDeviceConfig = field(default_factory=MasterDeviceConfig)
    operator: OperatorConfig = field(default_factory=OperatorConfig)
    task: list[dict[str, Any]] = field(default_factory=list)
    scaling: MotionScalingConfig = field(default_factory=MotionScalingConfig)
    smoothing: SmoothingConfig = field(default_factory=SmoothingConfig)
    controller: ImpedanceGains = field(default_factory=ImpedanceGains)
    feedback: FeedbackConfig = field(default_factory=FeedbackConfig)
    estimator: EstimatorSelection = field(default_factory=EstimatorSelection)
    clock: ClockConfig = field(default_factory=ClockConfig)
    record: RecordConfig = field(default_factory=RecordConfig)

    source: str = field("<scenario>")  # file it came from (not a TOML key)

    def validate(self) -> None:
        if not self.cameras:
            raise ValueError("at least one camera is needed")
        if self.estimator.camera >= len(self.cameras):
            raise ConfigError(
                self.source,
                "estimator.camera",
                f"camera index {self.estimator.camera} but only {len(self.cameras)} camera(s)",
            )
        self.parsed_task()

    def parsed_task(self) -> Task:
        return Task.from_list(self.task, self.source, "task")

    def scene(self) -> SceneConfig:
        """The slave scene this scenario describes."""
        return SceneConfig(
            timestep_s=self.timestep_s,
            arm=self.arm,
            instrument=self.instrument,
            tissue=self.tissue,
            cameras=self.cameras,
            lights=self.lights,
            sensor=self.sensor,
        )

    def run_duration_s(self) -> float:
        return self.duration_s if self.duration_s > 0 else self.parsed_task().duration_s + 0.5

    def to_toml(self) -> str:
        """The resolved scenario, every default written out."""
        data = to_dict(self)
        data.pop("source", None)
        return dumps_toml(data)


def _normalize(data: dict[str, Any]) -> dict[str, Any]:
    """Shorthands: `feedback.passivity = true|false` means feedback.passivity.enabled."""
    fb = data.get("feedback")
    if isinstance(fb, dict) and isinstance(fb.get("passivity"), bool):
        fb["passivity"] = {"enabled": fb["passivity"]}
    return data


def parse_override(text: str) -> tuple[list[str], Any]:
    """`a.b.c=value` -> (["a", "b", "c"], value parsed as TOML, or as a string)."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError("--set", text, "expected dotted.key=value")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return [p.strip() for p in key.strip().split(".")], value


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply `--set dotted.key=value` overrides to a raw scenario table (list index: a number)."""
    data = copy.deepcopy(data)
    for text in overrides:
        path, value = parse_override(text)
        node: Any = data
        for i, part in enumerate(path[:-1]):
            nxt_is_index = path[i + 1].isdigit()
            if isinstance(node, list):
                if not part.isdigit() or int(part) >= len(node):
                    raise ConfigError("--set", ".".join(path[: i + 1]), "no such list element")
                node = node[int(part)]
                continue
            if part not in node:
                if part in ("cameras", "lights") and nxt_is_index:
                    node[part] = [{}]  # the default list has one element
                elif part == "passivity" and isinstance(node.get(part), bool):
                    node[part] = {"enabled": node[part]}
                else:
                    node[part] = {}
            elif part == "passivity" and isinstance(node[part], bool):
                node[part] = {"enabled": node[part]}
            node = node[part]
        last = path[-1]
        if isinstance(node, list):
            if not last.isdigit() or int(last) >= len(node):
                raise ConfigError("--set", ".".join(path), "no such list element")
            node[int(last)] = value
        elif isinstance(node, dict):
            node[last] = value
        else:
            raise ConfigError("--set", ".".join(path), "is not a table")
    return data


def load_scenario(path: str | Path, overrides: list[str] | None = None) -> Scenario:
    """Read, override and validate a scenario file.

    Raises:
        ConfigError: naming the file, the key and the reason.
        FileNotFoundError: if the file does not exist.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"scenario file not found: {p}")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(str(p), "<toml>", f"not valid TOML: {e}") from None
    return scenario_from_dict(data, str(p), overrides)


def scenario_from_dict(
    data: dict[str, Any], source: str = "<scenario>", overrides: list[str] | None = None
) -> Scenario:
    """Validate a raw scenario table (see load_scenario)."""
    if "source" in data:
        raise ConfigError(source, "source", "unknown key")
    data = _normalize(apply_overrides(_normalize(copy.deepcopy(data)), overrides or []))
    data["source"] = source
    if "name" not in data:
        data["name"] = Path(source).stem
    return from_dict(Scenario, data, source)
