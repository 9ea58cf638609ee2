"""`--master zenoh`: an outside program holds the handle over documented zenoh keys; the loop
sends back the force to display and fades it out when the program goes silent."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from estimator.transport.session import free_loopback_port
from teleop.cli import main
from teleop.master_device import MasterDeviceConfig
from teleop.outside_master import (
    FLAG_FADING,
    FLAG_NO_STATE,
    MasterLinkConfig,
    MasterState,
    OutsideMaster,
    decode_force,
    decode_state,
    encode_state,
)

ROOT = Path(__file__).resolve().parents[2]
PUSH = ROOT / "scenarios" / "push.toml"


class _FakeLink:
    """Hands the master a state of a chosen age; keeps what it sends."""

    config = MasterLinkConfig()

    def __init__(self) -> None:
        self.state: MasterState | None = None
        self.age_s = 0.0
        self.sent: list[bytes] = []
        self.received = self.refused = 0
        self.last_error = ""

    def latest(self) -> tuple[MasterState | None, float]:
        return self.state, self.age_s if self.state is not None else float("inf")

    def send_force(self, payload: bytes) -> None:
        self.sent.append(payload)

    def close(self) -> None:
        pass


def test_state_messages_round_trip_and_bad_ones_are_refused() -> None:
    msg = encode_state(7, np.array([0.01, -0.02, 0.03]), np.array([0.1, 0.0, -0.1]), True, 5.0)
    st = decode_state(msg)
    assert st.seq == 7 and st.grasp and np.allclose(st.position_m, [0.01, -0.02, 0.03])
    assert np.allclose(st.velocity_m_s, [0.1, 0.0, -0.1]) and st.wall_s == 5.0
    for bad, says in (
        (msg[:-1], "bytes, expected"),
        (b"XXXX" + msg[4:], "magic"),
        (msg[:4] + (9).to_bytes(2, "little") + msg[6:], "version 9"),
        (encode_state(1, np.array([np.nan, 0, 0]), np.zeros(3), False, 0.0), "not finite"),
    ):
        with pytest.raises(ValueError, match=says):
            decode_state(bad)


def test_the_watchdog_fades_the_force_out_on_silence_and_back_in() -> None:
    """No state for longer than watchdog_s: the force sent falls linearly to zero over fade_s
    (flagged), the handle holds its last pose; states again: it comes back at the same rate.
    A request above the device's limit is clipped, a non-finite one sends zero."""
    link = _FakeLink()
    cfg = MasterDeviceConfig(force_limit_N=3.0)
    m = OutsideMaster(cfg, link, watchdog_s=0.05, fade_s=0.1)  # type: ignore[arg-type]
    m.reset(np.zeros(3))
    f = np.array([0.0, 0.0, 2.0])
    m.step(np.zeros(3), f, 0.001)  # no state yet: fading from the start, flagged
    flags, *_ = decode_force(link.sent[-1])
    assert flags & FLAG_NO_STATE and flags & FLAG_FADING
    link.state = MasterState(0, 0.0, np.array([0.01, 0.0, 0.0]), np.zeros(3), True)
    for _ in range(200):
        m.step(np.zeros(3), f, 0.001)
    assert m.gain == 1.0 and np.allclose(m.applied_force_N, f) and m.grasp_closed
    assert np.allclose(m.position_m, [0.01, 0.0, 0.0])
    link.age_s = 0.2  # silent
    forces = []
    for _ in range(150):
        m.step(np.zeros(3), f, 0.001)
        flags, _, _, sent, pos = decode_force(link.sent[-1])
        forces.append(sent[2])
        assert flags & FLAG_FADING and np.allclose(pos, [0.01, 0.0, 0.0])
    assert forces[49] == pytest.approx(2.0 * 0.5, abs=0.03)  # half way after 50 ms of 100
    assert forces[99] == 0.0 and forces[-1] == 0.0
    link.age_s = 0.0
    for _ in range(100):
        m.step(np.zeros(3), f, 0.001)
    assert m.gain == 1.0
    m.step(np.zeros(3), np.array([0.0, 0.0, 30.0]), 0.001)
    assert np.linalg.norm(m.applied_force_N) == pytest.approx(3.0)
    m.step(np.zeros(3), np.array([np.nan, 0.0, 0.0]), 0.001)
    assert np.all(m.applied_force_N == 0.0) and m.rejected_force_steps == 1


def test_an_outside_process_drives_the_loop_and_feels_the_tissue(tmp_path: Path) -> None:
    """A scripted master in its own process (`python -m teleop.scripted_master`) presses the
    handle down over zenoh: the slave follows into the tissue, the process receives the
    force to display every tick, and when it goes silent for 0.4 s the force it receives
    fades to zero (flagged) before it sends again."""
    port = free_loopback_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    record = tmp_path / "master.json"
    driver = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "teleop.scripted_master",
            "--endpoint",
            endpoint,
            "--seconds",
            "3.6",
            "--end-after-s",
            "5",
            "--depth",
            "0.05",  # master: 25 mm at the slave (k_p 0.5), 5 mm into the tissue below
            "--start-s",
            "0.3",
            "--press-s",
            "1.2",
            "--grasp",
            "--silence-at",
            "2.2",
            "--silence-s",
            # the fade takes fade_s = 0.1 s of loop time, 100 ticks: 1 s of wall-clock silence
            # covers them down to a real-time factor of 0.1 (a loaded machine ran at 0.15
            # and 0.4 s of silence ended mid-fade)
            "1.0",
            "--out",
            str(record),
        ],
        cwd=ROOT,
    )
    out = tmp_path / "run"
    try:
        code = main(
            [
                "run",
                str(PUSH),
                "--quiet",
                "--in-process",
                "--estimator",
                "oracle",
                "--clock",
                "realtime",
                "--master",
                "zenoh",
                "--master-endpoint",
                endpoint,
                "--set",
                "duration_s=4.0",
                "--out",
                str(out),
            ]
        )
        assert code == 0
        assert driver.wait(timeout=60) == 0
    finally:
        driver.kill()
    report = json.loads((out / "report.json").read_text())
    ml = report["master_link"]
    assert ml["kind"] == "zenoh" and ml["connected"] and ml["states_refused"] == 0
    assert ml["states_received"] > 1000
    assert report["ground_truth"]["peak_force_N"] > 0.3  # the slave reached the tissue
    got = json.loads(record.read_text())["received"]
    fz = np.array([abs(r["force_N"][2]) for r in got])
    assert fz.max() > 0.1  # the tissue's force reached the outside hand
    fading = [i for i, r in enumerate(got) if r["fading"] and i > len(got) // 3]
    assert fading, "the silence was not noticed"
    window = fz[fading[0] : fading[-1] + 1]
    assert window[0] > 0.05 and window.min() == 0.0  # faded out during the silence


def test_an_outside_master_needs_the_realtime_clock(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["run", str(PUSH), "--quiet", "--master", "zenoh", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and "master_link.kind" in err and "--clock realtime" in err
