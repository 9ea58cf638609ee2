"""Data-parallel training: `estimator train` under torchrun with two gloo CPU processes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from estimator.estimators.rcnn import load_rcnn
from estimator.experiments.synthetic import write_synthetic_episodes
from estimator.model_info import run_dir_of


def test_two_processes_train_one_model(tmp_path: Path) -> None:
    """Both ranks train in step (same final weights) and rank 0 saves a loadable model."""
    data = tmp_path / "data"
    write_synthetic_episodes(data, n_episodes=6, n_samples=100, size_px=32)
    out = tmp_path / "ddp" / "rcnn"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node=2",
        "--standalone",
        "-m",
        "estimator.cli",
        "train",
        "--data",
        str(data),
        "--out",
        str(out),
        "--case",
        "III",
        "--preset",
        "quick",
        "--no-progress",
        "--cnn-iterations",
        "4",
        "--lstm-iterations",
        "2",
    ]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ranks = [json.loads((run_dir_of(out) / "ranks" / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert [r["rank"] for r in ranks] == [0, 1]
    assert all(r["world_size"] == 2 for r in ranks)
    assert ranks[0]["pid"] != ranks[1]["pid"]
    assert ranks[0]["steps"] == ranks[1]["steps"] == {"cnn": 4, "lstm": 2}
    assert ranks[0]["parameters_sum"] == ranks[1]["parameters_sum"]  # replicas stayed equal
    loaded = load_rcnn(out)
    assert loaded.meta["training"]["world_size"] == 2
    assert loaded.model.config.case == "III"


def test_two_processes_refresh_the_same_stored_states(tmp_path: Path) -> None:
    """With --stored-state each rank refreshes the states from the same weights: the replicas
    stay equal through the epoch boundaries where the states are recomputed."""
    data = tmp_path / "data"
    write_synthetic_episodes(data, n_episodes=6, n_samples=100, size_px=32)
    out = tmp_path / "ddp" / "tool"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--standalone"]
    cmd += ["-m", "estimator.cli", "train", "--data", str(data), "--out", str(out)]
    cmd += ["--case", "I", "--preset", "quick", "--no-progress", "--stored-state"]
    cmd += ["--lstm-epochs", "3"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ranks = [json.loads((run_dir_of(out) / "ranks" / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert ranks[0]["steps"] == ranks[1]["steps"] and ranks[0]["steps"]["lstm"] >= 2
    assert ranks[0]["parameters_sum"] == ranks[1]["parameters_sum"]
    plan = json.loads((run_dir_of(out) / "plan.json").read_text())
    assert plan["plan"]["lstm"]["stored_state"] is True
