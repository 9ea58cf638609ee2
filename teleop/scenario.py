"""Scenario files: one TOML file names everything a run needs.

Tables: arm, instrument, tissue, [[cameras]], [[lights]], sensor, master, operator, [[task]],
scaling, slave_limits, smoothing, controller, feedback, estimator, clock, record. Unknown keys
and out-of-range values are refused with the file, the key and the reason.
"""

from __future__ import annotations

import copy
import dataclasses
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path
from typing import Any, NamedTuple

from robots.config import ConfigError, check_bounds, dumps_toml, field, from_dict, to_dict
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
from teleop.motion_scaling import MotionScalingConfig, SlaveLimits, SlaveLimitsConfig
from teleop.operator import OperatorConfig, Task
from teleop.outside_master import MasterLinkConfig
from teleop.passivity import PASSIVITY_MODES
from teleop.smoothing import SmoothingConfig


@dataclass
class EstimatorSelection:
    """Which estimator gives the feedback, and where it runs."""

    name: str = "oracle"  # a registered estimator (`estimator list`)
    model: str = ""  # model file for learned estimators (safetensors + JSON)
    options: dict[str, Any] = field(default_factory=dict)  # extra keyword options
    endpoint: str = ""  # connect to a running service here instead of spawning one
    credentials: str = ""  # with endpoint: the service's credentials file (user:password)
    tls: str = ""  # with a tls/ endpoint: the client's certificate set (ca.pem, client.*)
    camera: int = field(0, min=0)  # which camera's frames the estimator sees
    # keep a second service loaded, idle, for a restart to take over (spawned services only)
    standby: bool = False

    def validate(self) -> None:
        if self.standby and self.endpoint:
            raise ValueError(
                "standby: a standby service is spawned beside ours; it cannot be used with "
                f"endpoint = {self.endpoint!r} (a service running elsewhere)"
            )
        if (self.credentials or self.tls) and not self.endpoint:
            raise ValueError(
                "credentials and tls name what a running service requires: give endpoint "
                "too (a spawned service gets fresh credentials of its own)"
            )
        if self.endpoint:
            from estimator.transport.session import check_endpoint

            check_endpoint(self.endpoint)  # before a run starts, not when it connects
            if self.endpoint.startswith("tls/") and not self.tls:
                raise ValueError(
                    f"endpoint = {self.endpoint!r} is TLS: give tls = DIR, the client's "
                    "certificate set (`estimator certs` makes one)"
                )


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

    youngs_modulus_Pa: Range = field(default_factory=lambda: Range(2.25e4, 4.5e4))
    thickness_m: Range = field(default_factory=lambda: Range(0.015, 0.025))
    tissue_offset_m: Range = field(default_factory=lambda: Range(-0.01, 0.01))  # x, y shift
    tissue_yaw_rad: Range = field(default_factory=lambda: Range(-0.3, 0.3))
    # [m] raises (lowers) the tissue surface; the scripted operator does not know it, so the
    # tool's height alone no longer says how deep it is in the tissue
    tissue_height_m: Range = field(default_factory=lambda: Range(0.0, 0.0))
    camera_jitter_m: Range = field(default_factory=lambda: Range(0.0, 0.02))  # position noise
    light_scale: Range = field(default_factory=lambda: Range(0.7, 1.2))
    depth_scale: Range = field(default_factory=lambda: Range(0.6, 1.3))  # press depth / pull
    path_offset_m: Range = field(default_factory=lambda: Range(-0.012, 0.012))  # contact point
    speed_scale: Range = field(default_factory=lambda: Range(0.8, 1.25))  # task durations
    # [rad] turns the horizontal part of every pull direction (drags, lateral pulls) about
    # the master's vertical axis; the default (0, 0) keeps the scenario's directions
    drag_yaw_rad: Range = field(default_factory=lambda: Range(0.0, 0.0))
    task: str = field("", choices=("", "push", "pull"))  # label; "" takes the scenario name

    def validate(self) -> None:
        # a range may only draw values the scenario itself accepts, so that a bad range is
        # refused under its own key instead of as a drawn value of another key
        for name, bounds in _record_range_bounds().items():
            r = getattr(self, name)
            for end, value in (("lo", r.lo), ("hi", r.hi)):
                try:
                    check_bounds("record", f"{name}.{end}", value, bounds)
                except ConfigError as e:
                    raise ValueError(f"{e.key} {e.reason}") from None


def _record_range_bounds() -> dict[str, dict[str, Any]]:
    """Bounds of the values each [record] range draws: the tissue key's own for the moduli and
    thicknesses drawn as that key; scales above 0 (durations are divided by speed_scale)."""
    tissue = {f.name: dict(f.metadata) for f in dataclasses.fields(TissueConfig)}
    return {
        "youngs_modulus_Pa": tissue["youngs_modulus_Pa"],
        "thickness_m": tissue["thickness_m"],
        "camera_jitter_m": {"min": 0.0},
        "light_scale": {"min": 0.0},
        "depth_scale": {"gt": 0.0},
        "speed_scale": {"gt": 0.0},
    }


@dataclass
class Scenario:
    """A complete, validated run description."""

    name: str = "unnamed"
    description: str = ""
    duration_s: float = field(0.0, min=0.0)  # 0: the task's length plus 0.5 s
    seed: int = field(0, min=0)  # numpy's generators take non-negative seeds only
    # physics and haptic tick [s]; measured (push, pull with oracle): 0.002 s tracks 1 ms within
    # 0.01 NRMSE, at 0.003 s the tool chatters on the tissue (NRMSE 0.98, peak force 2.7x)
    timestep_s: float = field(0.001, gt=0.0, max=0.002)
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
    slave_limits: SlaveLimitsConfig = field(default_factory=SlaveLimitsConfig)
    smoothing: SmoothingConfig = field(default_factory=SmoothingConfig)
    controller: ImpedanceGains = field(default_factory=ImpedanceGains)
    feedback: FeedbackConfig = field(default_factory=FeedbackConfig)
    estimator: EstimatorSelection = field(default_factory=EstimatorSelection)
    clock: ClockConfig = field(default_factory=ClockConfig)
    master_link: MasterLinkConfig = field(default_factory=MasterLinkConfig)
    record: RecordConfig = field(default_factory=RecordConfig)

    source: str = field("<scenario>")  # file it came from (not a TOML key)

    def validate(self) -> None:
        if not self.cameras:
            raise ConfigError(self.source, "cameras", "at least one camera is needed")
        if self.estimator.camera >= len(self.cameras):
            raise ConfigError(
                self.source,
                "estimator.camera",
                f"camera index {self.estimator.camera} but only {len(self.cameras)} camera(s)",
            )
        self.parsed_task()
        self.slave_target_limits()
        if self.master_link.kind == "zenoh" and self.clock.kind != "realtime":
            raise ConfigError(
                self.source,
                "master_link.kind",
                "an outside master (zenoh) holds a real hand: it needs the realtime clock "
                "(--clock realtime)",
            )
        if 0.0 < self.duration_s < self.timestep_s:
            raise ConfigError(
                self.source,
                "duration_s",
                f"{self.duration_s!r} s is shorter than one tick ({self.timestep_s} s); "
                "0 runs the task's length",
            )
        if not self.task:
            raise ConfigError(
                self.source,
                "task",
                "no task: a scenario needs at least one [[task]] primitive (see "
                "scenarios/push.toml)",
            )

    def parsed_task(self) -> Task:
        return Task.from_list(self.task, self.source, "task")

    def slave_target_limits(self) -> SlaveLimits:
        """The slave-side limits on the tool-tip target, the floor placed under this tissue.

        Raises:
            ConfigError: The box's top lies below the floor, so no target would be allowed.
        """
        lim, surface_z = self.slave_limits, self.tissue.pos_m[2]
        depth = lim.depth_limit_m(self.tissue.thickness_m)
        top = lim.workspace_max_m
        if depth is not None and top is not None and top[2] < surface_z - depth:
            raise ConfigError(
                self.source,
                "slave_limits.workspace_max_m",
                f"its z ({1e3 * top[2]:.1f} mm) lies below the floor, {1e3 * depth:.1f} mm "
                "(max_depth_m, or the tissue's thickness) under the tissue surface at z = "
                f"{1e3 * surface_z:.1f} mm (as this scenario places the tissue; a recording "
                "draws its height and thickness per episode): no target would be allowed",
            )
        return SlaveLimits.from_config(lim, surface_z, self.tissue.thickness_m)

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
    """Shorthands: `feedback.passivity = true|false` means feedback.passivity.enabled, and
    `feedback.passivity = "off"|"master"|"bilateral"` means feedback.passivity.mode."""
    fb = data.get("feedback")
    if isinstance(fb, dict):
        fb["passivity"] = _passivity_table(fb.get("passivity"))
        if fb["passivity"] is None:
            del fb["passivity"]
    return data


def _passivity_table(value: Any) -> Any:
    """The table a `feedback.passivity` shorthand stands for (other values unchanged)."""
    if isinstance(value, bool):
        return {"enabled": value}
    if isinstance(value, str) and value in PASSIVITY_MODES:
        return {"mode": value, "enabled": True}
    return value


#: What marks a --set value as meant for TOML (a list, table, quoted string, number): one
#: that does not parse is refused rather than taken as a string.
_TOML_MARKS = frozenset("[]{},=\"'")


def _bare_word(raw: str) -> bool:
    """Whether an unparsable value reads as an unquoted string (`rcnn`, `models/x.json`)."""
    first = raw[:1]
    return not (set(raw) & _TOML_MARKS) and not (first.isdigit() or first in ("+", "-"))


class Override(NamedTuple):
    """One value set over a scenario's: `--set dotted.key=value` or a command-line flag.

    Attributes:
        path: The dotted key split at its dots (`cameras.0.width` -> cameras, 0, width).
        value: The value, already parsed (a flag's value is never re-read as TOML).
        origin: Where it came from, as the user wrote it (`--set`, `--seed`), which an error
            about this key names first (``--set (over push.toml)``), not the file alone.
    """

    path: list[str]
    value: Any
    origin: str = "--set"

    @property
    def key(self) -> str:
        return ".".join(self.path)


def parse_override(text: str, where: str = "--set") -> tuple[list[str], Any]:
    """`a.b.c=value` -> (["a", "b", "c"], value parsed as TOML, or as a string).

    A value that is not TOML is taken as a string when it is a bare word (`arm.name=ur5`).

    Raises:
        ConfigError: No `=`; a value that holds a line break (a --set value is one line: TOML
            would read what follows it as more keys, and the rest would be lost); or a value
            that looks like TOML (brackets, braces, commas, quotes, a leading digit or sign)
            but does not parse; `where` is its source.
    """
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(where, text, "expected dotted.key=value")
    raw = raw.strip()
    if "\n" in raw or "\r" in raw:
        raise ConfigError(
            where,
            key.strip(),
            f"{raw!r} holds a line break: a --set value is one line (write \\n inside a "
            "quoted TOML string for one)",
        )
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError as e:
        if not _bare_word(raw):
            raise ConfigError(
                where, key.strip(), f"{raw!r} is not a TOML value ({e}); quote a string"
            ) from None
        value = raw
    return [p.strip() for p in key.strip().split(".")], value


def as_override(item: str | Override, source: str = "<scenario>") -> Override:
    """`item` as an `Override` (a `--set` text is parsed; its errors name it over `source`)."""
    if isinstance(item, Override):
        return item
    path, value = parse_override(item, f"--set (over {source})")
    return Override(path, value, "--set")


def _defaults() -> dict[str, Any]:
    """The default scenario as a raw table: what an override of an absent key starts from."""
    data = to_dict(Scenario())
    data.pop("source", None)
    return data


def _list_index(node: list[Any], part: str, where: str, key: str) -> int:
    if not part.isdigit():
        raise ConfigError(where, key, f"{part!r} is not a list index")
    if int(part) >= len(node):
        raise ConfigError(where, key, f"no such list element (the list has {len(node)})")
    return int(part)


def apply_overrides(
    data: dict[str, Any], overrides: Sequence[str | Override], source: str = "<scenario>"
) -> dict[str, Any]:
    """Apply `--set dotted.key=value` overrides (texts or `Override`s) to a raw scenario table.

    A number in the path indexes a list (`cameras.0.width`, `tissue.size_m.1`). A key the file
    leaves out starts from its default, so any field can be overridden, list elements of
    defaults included; a key that is not a field is left for validation to refuse. Errors
    name the override's origin (`--set`, `--seed`), not the file.
    """
    data = copy.deepcopy(data)
    defaults = _defaults()
    for item in overrides:
        ov = as_override(item, source)
        path, value, where = ov.path, ov.value, f"{ov.origin} (over {source})"
        node: Any = data
        default: Any = defaults
        for i, part in enumerate(path):
            key = ".".join(path[: i + 1])
            last = i == len(path) - 1
            if isinstance(node, list):
                idx = _list_index(node, part, where, key)
                if last:
                    node[idx] = value
                    break
                default = default[min(idx, len(default) - 1)] if default else None
                node = node[idx]
                continue
            if not isinstance(node, dict):
                raise ConfigError(where, ".".join(path[:i]), "is not a table")
            if last:
                node[part] = value
                break
            sub_default = default.get(part) if isinstance(default, dict) else None
            if part not in node:
                node[part] = (
                    copy.deepcopy(sub_default) if isinstance(sub_default, dict | list) else {}
                )
            if part == "passivity":
                node[part] = _passivity_table(node[part])
            node, default = node[part], sub_default
    return data


def find_scenario(path: str | Path) -> Path:
    """The scenario file `path` names: the file itself, or, when it does not exist and reads
    ``scenarios/NAME.toml`` (or ``NAME.toml``), the shipped scenario of that name (found
    through importlib.resources, so an installed package runs its scenarios from any folder).

    Raises:
        FileNotFoundError: Neither exists, or `path` is a folder.
    """
    p = Path(path)
    if p.is_dir():
        raise FileNotFoundError(f"{p} is a folder, not a scenario file")
    if p.is_file():
        return p
    if not p.is_absolute() and p.parent in (Path("."), Path("scenarios")):
        shipped = Path(str(files("teleop") / "scenarios" / p.name))
        if shipped.is_file():
            return shipped
    raise FileNotFoundError(f"scenario file not found: {p}")


def load_scenario(path: str | Path, overrides: Sequence[str | Override] | None = None) -> Scenario:
    """Read, override and validate a scenario file.

    Raises:
        ConfigError: naming the file (or the override: `--set`, `--seed`), the key and the
            reason.
        FileNotFoundError: if the file does not exist.
    """
    p = find_scenario(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError as e:
        raise ConfigError(str(p), "<toml>", f"not UTF-8 text (TOML must be): {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(str(p), "<toml>", f"not valid TOML: {e}") from None
    if not data:
        raise ConfigError(
            str(p),
            "<toml>",
            "the file sets nothing: a scenario needs at least its [[task]] (see "
            "scenarios/push.toml)",
        )
    return scenario_from_dict(data, str(p), overrides)


def _blamed(e: ConfigError, overrides: list[Override]) -> ConfigError:
    """`e` attributed to the override that set its key (the last one, or the one whose key
    holds it: ``--seed (over push.toml)``), else as it is."""
    for ov in reversed(overrides):
        k = ov.key
        if e.key == k or e.key.startswith(k + ".") or k.startswith(e.key + "."):
            if e.source.startswith("--"):
                return e
            return ConfigError(f"{ov.origin} (over {e.source})", e.key, e.reason)
    return e


def _check_passivity_shorthand(data: dict[str, Any], source: str) -> None:
    fb = data.get("feedback")
    value = fb.get("passivity") if isinstance(fb, dict) else None
    if value is not None and not isinstance(value, dict | bool):
        modes = ", ".join(f'"{m}"' for m in PASSIVITY_MODES)
        raise ConfigError(
            source,
            "feedback.passivity",
            f"must be one of {modes}, true, false or a table (mode, ...), got {value!r}",
        )


def scenario_from_dict(
    data: dict[str, Any],
    source: str = "<scenario>",
    overrides: Sequence[str | Override] | None = None,
) -> Scenario:
    """Validate a raw scenario table (see load_scenario)."""
    if "source" in data:
        raise ConfigError(source, "source", "unknown key")
    ovs = [as_override(o, source) for o in overrides or []]
    try:
        data = _normalize(apply_overrides(_normalize(copy.deepcopy(data)), list(ovs), source))
        _check_passivity_shorthand(data, source)
        data["source"] = source
        if "name" not in data:
            data["name"] = Path(source).stem
        try:
            return from_dict(Scenario, data, source)
        except ConfigError as e:
            if "." not in e.key and e.reason.startswith("unknown key"):
                # `source` is the loader's bookkeeping, not a key a file may set
                raise ConfigError(e.source, e.key, e.reason.replace("source, ", "")) from None
            raise
    except ConfigError as e:
        raise _blamed(e, ovs) from None
