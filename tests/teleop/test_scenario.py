"""Scenario files: loading, `--set` overrides, validation errors, the resolved round trip."""

import dataclasses
from pathlib import Path

import pytest

from robots.config import ConfigError
from teleop.cli import EXIT_USAGE, main
from teleop.scenario import Scenario, load_scenario, parse_override

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = sorted((ROOT / "scenarios").glob("*.toml"))
PUSH = ROOT / "scenarios" / "push.toml"

# (override, key named in the error, reason named in the error)
BAD_OVERRIDES = [
    ("bogus=1", "bogus", "unknown key"),
    ("tissue.stiffness=3", "tissue.stiffness", "unknown key"),
    ('arm.name="kuka"', "arm.name", "must be one of 'panda', 'ur5', got 'kuka'"),
    ("tissue.youngs_modulus_Pa=-1", "tissue.youngs_modulus_Pa", "must be > 0.0, got -1.0"),
    ("controller.stiffness_N_per_m=-5", "controller.stiffness_N_per_m", "must be > 0.0"),
    ("cameras.0.width=0", "cameras.0.width", "must be >= 1, got 0"),
    ('task.1.type="jump"', "task.1.type", "unknown primitive type 'jump'"),
    ("task.2.depth_m=-0.01", "task.2.depth_m", "must be > 0.0"),
    ("cameras.3.width=64", "cameras.3", "no such list element"),
    ("tissue.youngs_modulus_Pa.x=1", "tissue.youngs_modulus_Pa", "is not a table"),
    ('feedback.passivity.observer="sensor"', "feedback.passivity.observer", "must be one of"),
    ("seed=1.5", "seed", "must be an integer"),
    # each value in its field's range, the pair refused by the table's own check
    ("tissue.size_m=[0.1, -0.05]", "tissue", "size_m must be positive"),
    ("tissue.contact_cell_m=0.003", "tissue.contact_cell_m", "must be <= 0.0025"),
    ("seed=-1", "seed", "must be >= 0, got -1"),
    ('estimator.endpoint="foo"', "estimator", "'foo' is not of the form PROTO/HOST:PORT"),
    ("scaling.force_scale=[1,", "scaling.force_scale", "'[1,' is not a TOML value"),
]


def same(a: Scenario, b: Scenario) -> bool:
    """Equal in every field but the file they came from."""
    return a == dataclasses.replace(b, source=a.source)


def test_scenario_files_exist():
    """The issue's six scenarios ship in scenarios/."""
    names = {p.stem for p in SCENARIOS}
    assert {"push", "pull", "palpate", "free_space", "stiff_contact", "delay"} <= names


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_every_scenario_loads(path):
    """Each shipped file validates, is named after its file and has a task to run."""
    scn = load_scenario(path)
    assert scn.name == path.stem
    assert scn.source == str(path)
    assert scn.parsed_task().primitives
    assert scn.run_duration_s() > 1.0


def test_set_overrides_fields_list_elements_and_passivity_shorthand():
    """`--set dotted.key=value` reaches scalars, tables, list elements and the passivity switch."""
    base = load_scenario(PUSH)
    scn = load_scenario(
        PUSH,
        [
            "tissue.youngs_modulus_Pa=8000",
            "cameras.0.width=64",
            "cameras.0.pos_m=[0.7, 0.1, 0.3]",
            "tissue.size_m.1=0.12",  # element of a list the file leaves at its default
            "task.2.depth_m=0.01",  # element of a [[task]] array in the file
            "feedback.passivity=false",
            'estimator.name="zero"',
            "estimator.options.gain_per_s=10",
            "clock.latency_ms=20",
            "arm.name=ur5",  # a bare word is taken as a string
        ],
    )
    assert scn.tissue.youngs_modulus_Pa == 8000.0
    assert scn.cameras[0].width == 64 and scn.cameras[0].height == base.cameras[0].height
    assert scn.cameras[0].pos_m == (0.7, 0.1, 0.3)
    assert scn.tissue.size_m == (base.tissue.size_m[0], 0.12)
    assert scn.task[2]["depth_m"] == 0.01 and scn.task[2]["type"] == "press"
    assert scn.feedback.passivity.enabled is False
    assert scn.feedback.passivity.observer == base.feedback.passivity.observer
    assert scn.estimator.name == "zero" and scn.estimator.options == {"gain_per_s": 10}
    assert scn.clock.latency_ms == 20.0
    assert scn.arm.name == "ur5"
    # untouched fields keep the file's values
    assert scn.scaling == base.scaling and scn.task[0] == base.task[0]


@pytest.mark.parametrize(
    "raw", ["rcnn", "models/rcnn_compact_IIIA.json", "./x.json", "tcp/10.0.0.5:7447", "a b"]
)
def test_set_takes_a_bare_word_as_a_string(raw):
    """A value that is not TOML but a bare word (no brackets, braces, commas, quotes, `=`, no
    leading digit or sign) is the string itself."""
    assert parse_override(f"estimator.model={raw}") == (["estimator", "model"], raw)


@pytest.mark.parametrize("raw", ["[1,", "{a = 1", "1,2", "1.2.3", "-x", "'open", '"open', "a=b"])
def test_set_refuses_a_broken_toml_value(raw):
    """A value that looks like TOML but does not parse is refused naming the key and the TOML
    error, not read as a string that fails later."""
    with pytest.raises(ConfigError) as info:
        load_scenario(PUSH, [f"scaling.force_scale={raw}"])
    assert info.value.key == "scaling.force_scale"
    assert f"{raw!r} is not a TOML value (" in info.value.reason
    assert str(PUSH) in info.value.source


def test_set_passivity_table_keys_and_later_overrides_win():
    """`feedback.passivity.enabled` and the shorthand agree; the last --set of a key wins."""
    a = load_scenario(PUSH, ["feedback.passivity=false", "feedback.passivity.observer=two_port"])
    assert not a.feedback.passivity.enabled and a.feedback.passivity.observer == "two_port"
    b = load_scenario(PUSH, ["feedback.passivity.enabled=false", "feedback.passivity=true"])
    assert b.feedback.passivity.enabled


def test_set_does_not_touch_the_file(tmp_path):
    """Overrides apply to the loaded table, never to the file on disk."""
    path = tmp_path / "s.toml"
    path.write_text(PUSH.read_text())
    load_scenario(path, ["tissue.youngs_modulus_Pa=8000"])
    assert path.read_text() == PUSH.read_text()


@pytest.mark.parametrize("override,key,reason", BAD_OVERRIDES, ids=[b[0] for b in BAD_OVERRIDES])
def test_bad_override_names_file_key_and_reason(override, key, reason):
    """A refused value raises ConfigError naming the scenario file, the key and why."""
    with pytest.raises(ConfigError) as info:
        load_scenario(PUSH, [override])
    e = info.value
    assert str(PUSH) in e.source
    assert e.key == key
    assert reason in e.reason
    assert str(PUSH) in str(e) and key in str(e) and reason in str(e)


def test_unknown_key_message_lists_the_real_keys_only():
    """The list of known keys is the file's vocabulary, not the loader's bookkeeping."""
    with pytest.raises(ConfigError) as info:
        load_scenario(PUSH, ["bogus=1"])
    assert "tissue" in info.value.reason and "source" not in info.value.reason


def test_set_without_equals_is_refused():
    """`--set key` with no value names the argument."""
    with pytest.raises(ConfigError, match="expected dotted.key=value"):
        load_scenario(PUSH, ["tissue.youngs_modulus_Pa"])


@pytest.mark.parametrize(
    "text,key,reason",
    [
        ('[arm]\nname = "kuka"\n', "arm.name", "must be one of"),
        ("[tissue]\nyoungs_modulus_Pa = -1.0\n", "tissue.youngs_modulus_Pa", "must be > 0.0"),
        ("[[cameras]]\nwidth = 0\n", "cameras.0.width", "must be >= 1"),
        ('[[task]]\ntype = "teleport"\n', "task.0.type", "unknown primitive type"),
        ('[[task]]\ntype = "press"\nduration_s = 1.0\n', "task.0", "depth_m or force_N"),
        ("[master]\nmass = 0.2\n", "master.mass", "unknown key"),
        ("source = 'x'\n", "source", "unknown key"),
        ("[tissue\n", "<toml>", "not valid TOML"),
        (
            '[estimator]\nstandby = true\nendpoint = "tcp/127.0.0.1:7447"\n',
            "estimator",
            "cannot be used with endpoint",
        ),
        ('[estimator]\nstandby = "yes"\n', "estimator.standby", "true or false"),
        (
            "[[cameras]]\npos_m = [0.5, 0.0, 0.1]\nlook_at_m = [0.5, 0.0, 0.1]\n",
            "cameras.0",
            "look_at_m must differ from pos_m",
        ),
        ("[[lights]]\ndir = [0.0, 0.0, 0.0]\n", "lights.0", "dir must not be zero"),
        ("timestep_s = 0.003\n", "timestep_s", "must be <= 0.002"),
        ("duration_s = 0.0004\n", "duration_s", "shorter than one tick"),
        (
            "[record]\nspeed_scale = { lo = 0.0, hi = 1.0 }\n",
            "record",
            "speed_scale.lo must be > 0",
        ),
        (
            "[record]\ndepth_scale = { lo = -1.0, hi = 1.0 }\n",
            "record",
            "depth_scale.lo must be > 0",
        ),
        (
            "[record]\nyoungs_modulus_Pa = { lo = -5.0, hi = -1.0 }\n",
            "record",
            "youngs_modulus_Pa.lo must be > 0",
        ),
        (
            "[record]\nthickness_m = { lo = 0.01, hi = 0.5 }\n",
            "record",
            "thickness_m.hi must be <= 0.2",
        ),
        (
            "[record]\ncamera_jitter_m = { lo = -0.01, hi = 0.0 }\n",
            "record",
            "camera_jitter_m.lo must be >= 0",
        ),
    ],
    ids="robot stiffness resolution primitive press key source toml standby-endpoint "
    "standby-type camera-look-at light-dir timestep duration record-speed record-depth "
    "record-modulus record-thickness record-jitter".split(),
)
def test_bad_file_names_file_key_and_reason(tmp_path, text, key, reason):
    """Errors in the file itself name that file, the offending key and the reason."""
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    assert info.value.source == str(path)
    assert info.value.key == key
    assert reason in info.value.reason


def test_missing_file_is_file_not_found(tmp_path):
    """A path that does not exist, or a folder, is a FileNotFoundError naming it."""
    with pytest.raises(FileNotFoundError, match="nope.toml"):
        load_scenario(tmp_path / "nope.toml")
    with pytest.raises(FileNotFoundError, match="is a folder, not a scenario file"):
        load_scenario(tmp_path)


def test_a_file_that_is_not_utf8_is_a_config_error(tmp_path):
    """Bytes that are not UTF-8 (TOML's encoding) are refused as a ConfigError naming the file,
    not a UnicodeDecodeError."""
    path = tmp_path / "binary.toml"
    path.write_bytes(b"\xff\xfe garbage")
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    assert info.value.source == str(path) and "not UTF-8" in info.value.reason


@pytest.mark.parametrize(
    "override,key,reason", BAD_OVERRIDES[:7], ids=[b[0] for b in BAD_OVERRIDES[:7]]
)
def test_cli_exits_2_with_file_key_reason_and_writes_nothing(
    tmp_path, capsys, override, key, reason
):
    """`teleop run --set <bad>` exits 2, prints file, key and reason, and creates no output."""
    out = tmp_path / "out"
    code = main(["run", str(PUSH), "--in-process", "--quiet", "--out", str(out), "--set", override])
    assert code == EXIT_USAGE
    err = capsys.readouterr().err
    assert str(PUSH) in err and key in err and reason in err
    assert "Traceback" not in err
    assert not out.exists()


def test_cli_bad_file_exits_2_and_writes_nothing(tmp_path, capsys):
    """A scenario file with an error stops `teleop run` before anything is written."""
    path = tmp_path / "bad.toml"
    path.write_text('[arm]\nname = "kuka"\n')
    out = tmp_path / "out"
    assert main(["run", str(path), "--quiet", "--out", str(out)]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert str(path) in err and "arm.name" in err and "kuka" in err
    assert not out.exists()


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_resolved_scenario_round_trips(tmp_path, path):
    """to_toml() writes every field; loading it back gives the same scenario."""
    scn = load_scenario(path, ["cameras.0.width=64", "estimator.options.gain_per_s=10"])
    text = scn.to_toml()
    resolved = tmp_path / "scenario.toml"
    resolved.write_text(text)
    again = load_scenario(resolved)
    assert same(scn, again)
    assert again.to_toml() == text
    # defaults are written out, not left implicit
    assert "youngs_modulus_Pa" in text and "[feedback.passivity]" in text
