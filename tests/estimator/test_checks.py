"""Output folders are checked before any work: `out_dir_problem` names what is in the way."""

from __future__ import annotations

from pathlib import Path

import pytest

from estimator.checks import out_dir_problem
from teleop.cli import main as teleop_main

ROOT = Path(__file__).resolve().parents[2]


def test_a_new_folder_under_a_writable_one_is_fine_and_leaves_nothing(tmp_path: Path) -> None:
    assert out_dir_problem(tmp_path / "a" / "b") is None
    assert out_dir_problem(tmp_path) is None
    assert list(tmp_path.iterdir()) == []  # the write probe is gone


def test_a_file_in_the_way_is_named(tmp_path: Path) -> None:
    f = tmp_path / "f"
    f.write_text("x")
    assert out_dir_problem(f) == "exists and is not a folder"
    assert out_dir_problem(f / "sub") == f"cannot be created: {f} is a file"


@pytest.mark.skipif(not Path("/proc/self").exists(), reason="needs Linux /proc")
def test_a_pseudo_file_system_is_refused_even_for_root() -> None:
    """/proc passes os.access for root, but refuses new entries: the probe finds out."""
    why = out_dir_problem("/proc/teleop-out")
    assert why is not None and why.startswith("cannot be written: /proc")


@pytest.mark.skipif(not Path("/proc/self").exists(), reason="needs Linux /proc")
def test_teleop_run_refuses_such_an_out_before_running(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["run", str(ROOT / "scenarios" / "push.toml"), "--estimator", "oracle"]
    assert teleop_main([*argv, "--out", "/proc/teleop-out", "--quiet"]) == 2
    assert "/proc" in capsys.readouterr().err


def test_a_dangling_symlink_is_refused_up_front(tmp_path: Path) -> None:
    """`--out` a link to nothing, a folder under one, or under a link loop: named before
    anything runs (they used to pass and make the run crash after simulating, at mkdir)."""
    link = tmp_path / "out"
    link.symlink_to(tmp_path / "missing")
    want = f"is a symbolic link to {tmp_path / 'missing'}, which does not resolve"
    assert out_dir_problem(link) == want
    assert out_dir_problem(link / "sub") == f"cannot be created: {link} {want}"
    loop = tmp_path / "loop"
    loop.symlink_to(loop)
    assert "symbolic link to" in (out_dir_problem(loop / "sub") or "")
    target = tmp_path / "there"
    target.mkdir()
    good = tmp_path / "good"
    good.symlink_to(target)
    assert out_dir_problem(good) is None
    assert out_dir_problem(good / "new" / "deeper") is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["good", "loop", "out", "there"]
