"""Tests of the scripted operator and its task primitives."""

import numpy as np
import pytest

from robots.config import ConfigError
from teleop.master_device import MasterDevice, MasterDeviceConfig
from teleop.operator import OperatorConfig, Press, ScriptedOperator, Task

DT = 0.001


def run(task, display, seconds, cfg=None):
    """Close operator and master for `seconds`; `display(x, t)` gives the displayed force."""
    dev = MasterDevice(cfg or MasterDeviceConfig())
    op = ScriptedOperator(task)
    f_disp = np.zeros(3)
    trace = []
    for n in range(int(round(seconds / DT))):
        t = n * DT
        f_h = op.step(dev.position_m, dev.velocity_m_per_s, f_disp, t, DT)
        f_disp = display(dev.position_m, t)
        dev.step(f_h, f_disp, DT)
        trace.append((op.phase, dev.position_m, op.intent_position_m, op.grasp_closed))
    return dev, op, trace


def wall(stiffness_N_per_m, z0_m=0.0):
    """A displayed virtual wall below z0: pushes back up when pressed into."""
    return lambda x, t: np.array([0.0, 0.0, stiffness_N_per_m * max(0.0, z0_m - x[2])])


def test_parses_primitives_from_tables():
    """Tables with a type and parameters become the matching primitives, and round-trip."""
    task = Task.from_list(
        [
            {"type": "approach", "target_m": [0.0, 0.0, 0.01], "duration_s": 1},
            {"type": "press", "depth_m": 0.01, "duration_s": 2},
            {"type": "hold", "duration_s": 0.5},
            {"type": "grasp"},
            {"type": "pull", "distance_m": 0.01, "duration_s": 1},
            {"type": "release"},
            {"type": "palpate", "amplitude_m": 0.002, "frequencies_hz": [1, 3], "cycles": 2},
        ]
    )
    assert [p.type for p in task.primitives] == [
        "approach",
        "press",
        "hold",
        "grasp",
        "pull",
        "release",
        "palpate",
    ]
    assert isinstance(task.primitives[1], Press) and task.primitives[1].depth_m == 0.01
    assert task.duration_s == pytest.approx(1 + 2 + 0.5 + 0.3 + 1 + 0.3 + 2)
    assert Task.from_list(task.to_list()) == task


@pytest.mark.parametrize(
    ("items", "key"),
    [
        ([{"type": "poke"}], "task.0.type"),
        ([{"depth_m": 0.01}], "task.0.type"),
        ([{"type": "hold", "duration_s": 1}, {"type": "press", "duration_s": 1}], "task.1"),
        ([{"type": "press", "depth_m": 0.01, "force_N": 1.0}], "task.0"),
        ([{"type": "press", "depth_m": -0.01}], "task.0.depth_m"),
        ([{"type": "hold", "duration_s": 1, "speed": 2}], "task.0.speed"),
        ([{"type": "approach"}], "task.0.target_m"),
        (
            [{"type": "palpate", "amplitude_m": 0.001, "frequencies_hz": [0.0], "cycles": 1}],
            "task.0.frequencies_hz",
        ),
        ([{"type": "palpate", "amplitude_m": 0.001}], "task.0"),
    ],
)
def test_bad_primitives_are_refused_with_key(items, key):
    """Unknown types, unknown keys, missing, conflicting or out-of-range values name the key."""
    with pytest.raises(ConfigError) as err:
        Task.from_list(items, source="push.toml")
    assert err.value.source == "push.toml"
    assert err.value.key == key


def test_press_to_depth_without_feedback_reaches_depth():
    """In free space a press to depth brings the handle to the intended depth."""
    task = Task.from_list(
        [{"type": "press", "depth_m": 0.01, "duration_s": 0.5}, {"type": "hold", "duration_s": 1.0}]
    )
    dev, _, _ = run(task, lambda x, t: np.zeros(3), 1.5)
    assert dev.position_m[2] == pytest.approx(-0.01, abs=2e-4)


def test_resisting_force_pushes_the_master_back():
    """Same script with a displayed wall: the handle ends higher, pushed back by the feedback."""
    task = Task.from_list(
        [{"type": "press", "depth_m": 0.02, "duration_s": 0.5}, {"type": "hold", "duration_s": 1.0}]
    )
    free, _, _ = run(task, lambda x, t: np.zeros(3), 1.5)
    felt, _, _ = run(task, wall(200.0), 1.5)
    assert free.position_m[2] == pytest.approx(-0.02, abs=5e-4)
    assert felt.position_m[2] > free.position_m[2] + 0.005
    k_h = OperatorConfig().hand_stiffness_N_per_m
    assert felt.position_m[2] == pytest.approx(-0.02 * k_h / (k_h + 200.0), abs=3e-4)


def test_press_to_force_stops_when_force_is_felt():
    """Press to a force stops advancing once the felt force reaches the target."""
    task = Task.from_list(
        [{"type": "press", "force_N": 1.0, "duration_s": 2.0, "speed_m_per_s": 0.02}]
    )
    dev, op, _ = run(task, wall(500.0), 2.0)
    felt = 500.0 * max(0.0, -dev.position_m[2])
    assert felt == pytest.approx(1.0, abs=0.1)
    free, free_op, _ = run(task, lambda x, t: np.zeros(3), 2.0)
    assert free_op.intent_position_m[2] == pytest.approx(-0.04)  # no feedback: max depth
    assert op.intent_position_m[2] > -0.01


def test_grasp_button_and_phases_follow_the_script():
    """Grasp closes the button, release opens it, and the phase names follow the primitives."""
    task = Task.from_list(
        [
            {"type": "hold", "duration_s": 0.1},
            {"type": "grasp"},
            {"type": "pull", "distance_m": 0.005, "duration_s": 0.2},
            {"type": "release"},
        ]
    )
    _, op, trace = run(task, lambda x, t: np.zeros(3), 1.0)
    phases = [p for p, *_ in trace]
    assert phases[0] == "hold" and phases[-1] == "done"
    assert [p for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]] == [
        "hold",
        "grasp",
        "pull",
        "release",
        "done",
    ]
    grasp_by_phase = {p: g for p, _, _, g in trace}
    assert grasp_by_phase["hold"] is False and grasp_by_phase["pull"] is True
    assert op.grasp_closed is False


def test_palpation_oscillates_at_the_given_frequency_and_amplitude():
    """Palpation intent oscillates at the given frequency within the amplitude, about the start."""
    task = Task.from_list(
        [
            {
                "type": "palpate",
                "amplitude_m": 0.002,
                "frequencies_hz": [2.0],
                "duration_s": 2.0,
                "ramp_s": 0.1,
            }
        ]
    )
    _, _, trace = run(task, lambda x, t: np.zeros(3), 2.0)
    z = np.array([xd[2] for _, _, xd, _ in trace])
    assert np.max(np.abs(z)) <= 0.002 + 1e-12
    assert np.max(np.abs(z)) > 0.0019
    spectrum = np.abs(np.fft.rfft(z))
    assert np.fft.rfftfreq(z.size, DT)[np.argmax(spectrum)] == pytest.approx(2.0, abs=0.5)
    assert abs(z[-1]) < 1e-6  # faded out at the end
