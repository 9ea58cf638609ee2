"""The loop process pays only for what it runs: no torch for estimators that do not need it."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PUSH = ROOT / "scenarios" / "push.toml"

# Runs `teleop run` in a fresh interpreter (the estimator service in its own child process, as
# by default) and prints whether torch was imported in this, the loop's, process.
PROBE = """
import sys
from teleop.cli import main
code = main(sys.argv[1:])
loaded = sorted(m for m in sys.modules if m.startswith("estimator."))
print("exit", code, "torch" in sys.modules, loaded)
"""


def test_teleop_run_with_oracle_never_imports_torch_in_the_loop_process(tmp_path: Path) -> None:
    """`teleop run --estimator oracle` runs without importing torch (nor any learned estimator,
    nor the research subpackages) in the loop process: the registry loads estimators lazily."""
    argv = ["run", str(PUSH), "--estimator", "oracle", "--set", "duration_s=0.05", "--quiet"]
    argv += ["--out", str(tmp_path / "out")]
    done = subprocess.run(
        [sys.executable, "-c", PROBE, *argv], capture_output=True, text=True, timeout=300
    )
    last = done.stdout.strip().splitlines()[-1] if done.stdout.strip() else ""
    assert last.startswith("exit 0 False"), (last, done.stderr[-2000:])
    for research in ("data", "training", "evaluation", "analysis", "experiments", "models"):
        assert f"'estimator.{research}" not in last, last


def test_registry_lists_the_built_ins_without_importing_them() -> None:
    """`registry.available()` names every built-in estimator and imports none of them."""
    probe = (
        "import sys\nfrom estimator import registry\nnames = registry.available()\n"
        "print(sorted(names), 'torch' in sys.modules, "
        "any(m.startswith('estimator.estimators.') for m in sys.modules))"
    )
    done = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    names = ["armax", "momentum", "oracle", "rcnn", "tool-lstm", "video-lstm", "zero"]
    assert done.stdout.strip() == f"{names} False False"
