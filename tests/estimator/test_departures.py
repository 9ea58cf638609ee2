"""Each model's departures from the paper, named beside the numbers they change."""

from __future__ import annotations

import dataclasses

from estimator.training.departures import PAPER_PRESET_DEPARTURES, departures
from estimator.training.presets import resolve_plan


def _fields(plan: dict) -> dict[str, tuple[object, object]]:
    return {d.field: (d.ours, d.paper) for d in departures(plan)}


def test_the_paper_preset_departs_only_where_it_says_so() -> None:
    """The `paper` preset is tables 2 and 3: only the departures even it makes remain."""
    for case in ("I", "II", "III"):
        for loss in ("A", "B"):
            backbone = "compact" if case == "I" else "vgg16"
            found = _fields(resolve_plan("paper", case, loss, backbone).to_dict())
            assert set(found) == set(PAPER_PRESET_DEPARTURES), (case, loss, found)
            assert "model.peephole" not in found  # the paper preset has the peepholes


def test_the_cpu_preset_names_each_departure_with_the_papers_value() -> None:
    """cpu III-A: the compact CNN, velocity inputs, the x4 tool scale, no peepholes, rho(x) =
    x in stage 1, augmentation, and its budgets in epochs against the paper's iterations;
    bookkeeping is not listed; every listed field has a reason."""
    found = _fields(resolve_plan("cpu", "III", "A").to_dict())
    assert found["model.backbone"] == ("compact", "vgg16")
    assert found["model.input_size_px"] == (112, 224)
    assert found["model.tool_velocity_gain"] == (20.0, 0.0)
    assert found["model.tool_input_scale"] == (4.0, 1.0)
    assert found["cnn.loss_log_rho"] == (False, True)
    assert found["model.peephole"] == (False, True)  # peepholes off
    assert found["cnn.epochs"] == (8, "100000 it") and "cnn.iterations" not in found
    assert found["lstm.epochs"] == (40, "57900 it")
    assert found["lstm.window_stride"] == (8, 1)
    assert not any(k.endswith("checkpoint_every") or k == "cnn.eval_max_frames" for k in found)
    assert "model.dropout" not in found  # table 3's 0.25 in the video cases
    assert all(d.reason for d in departures(resolve_plan("cpu", "III", "A").to_dict()))
    tool_only = _fields(resolve_plan("cpu", "I", "A").to_dict())
    assert tool_only["model.dropout"] == (0.1, 0.75)
    assert not any(k.startswith("cnn.") for k in tool_only)


def test_options_of_a_run_are_departures_too() -> None:
    """A cell or stored state chosen on the command line shows up; an option left off (a
    stored plan leaves it out) does not."""
    plan = resolve_plan("cpu", "III", "A").with_cell("gru").with_stored_state(True, 0.5)
    found = _fields(plan.to_dict())
    assert found["model.cell"] == ("gru", "cifg")
    assert found["lstm.stored_state"] == (True, False)
    assert found["lstm.stored_state_share"] == (0.5, 1.0)
    stored = plan.to_dict()
    for key in ("stored_state", "stored_state_share", "tool_position_jitter_m"):
        stored["lstm"].pop(key)
    assert not any(k.startswith("lstm.stored") for k in _fields(stored))
    reduced = dataclasses.replace(plan, max_train_episodes=5)
    assert _fields(reduced.to_dict())["max_train_episodes"] == (5, None)
