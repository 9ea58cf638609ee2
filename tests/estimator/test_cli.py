"""The `estimator` CLI: plugin estimators are listed, unknown names exit 2, verbs can be added."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import pytest

from estimator import cli
from estimator.transport import serve


def run_cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "estimator.cli", *args],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )


def test_list_shows_builtin_and_entry_point_estimators(plugin_env: dict[str, str]) -> None:
    """`estimator list` names plugins found through the entry-point group, with their docstring."""
    out = run_cli("list", env=plugin_env)
    assert out.returncode == 0, out.stderr
    lines = {line.split()[0]: line for line in out.stdout.splitlines()}
    assert {"oracle", "zero", "nan-estimator", "hang-estimator", "counter-estimator"} <= set(lines)
    assert "Returns a NaN wrench" in lines["nan-estimator"]
    assert "Always returns a zero wrench" in lines["zero"]


def test_unknown_estimator_exits_2_listing_available() -> None:
    """`serve --estimator nope` exits with code 2 and names the estimators that exist."""
    out = run_cli("serve", "--estimator", "nope")
    assert out.returncode == cli.EXIT_USAGE == 2
    assert "unknown estimator 'nope'" in out.stderr and "oracle" in out.stderr


def test_listen_and_connect_are_exclusive() -> None:
    """`serve` refuses --listen together with --connect (argparse usage error, code 2)."""
    out = run_cli(
        "serve", "--estimator", "zero", "--listen", "tcp/127.0.0.1:0", "--connect", "tcp/h:1"
    )
    assert out.returncode == 2 and "not allowed with" in out.stderr


def test_registered_command_is_parsed_and_run(monkeypatch: pytest.MonkeyPatch) -> None:
    """A verb added with register_command shows in the parser and its exit code is returned."""
    cli._load_command_modules()  # the real verbs into the real table before it is copied
    monkeypatch.setattr(cli, "COMMANDS", dict(cli.COMMANDS))
    seen: list[int] = []

    def add_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--n", type=int, default=1)

    def run(args: argparse.Namespace) -> int:
        seen.append(args.n)
        return 7

    cli.register_command("hello", add_args, run, "say hello")
    assert cli.main(["hello", "--n", "3"]) == 7 and seen == [3]
    assert "hello" in cli.build_parser().format_help()
    with pytest.raises(ValueError, match="already registered"):
        cli.register_command("hello", add_args, lambda a: 0)


def test_option_values_are_json_or_strings() -> None:
    """--option KEY=VALUE reads VALUE as JSON when it is JSON, else as a string."""
    assert serve._option("hang_after=2") == ("hang_after", 2)
    assert serve._option("backbone=vgg16") == ("backbone", "vgg16")
    with pytest.raises(argparse.ArgumentTypeError):
        serve._option("novalue")


def test_ctrl_c_exits_130_and_says_how_train_resumes(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """A KeyboardInterrupt in a command ends it with exit code 130 and one line, no
    traceback; for `train` the line says that --resume goes on from the last checkpoint."""
    import estimator.cli as cli

    def interrupted(args: object) -> int:
        raise KeyboardInterrupt

    def add_out(p: argparse.ArgumentParser) -> None:
        p.add_argument("--out")

    # stand-ins under the two names (the real commands may be registered in another dict)
    monkeypatch.setattr(cli, "_load_command_modules", lambda: None)
    for name in ("train", "list"):
        monkeypatch.setitem(cli.COMMANDS, name, cli.Command(add_out, interrupted, ""))
    assert cli.main(["train", "--out", str(tmp_path / "m")]) == 130
    err = capsys.readouterr().err
    assert "interrupted" in err and "--resume" in err and "Traceback" not in err
    assert cli.main(["list"]) == 130
    assert "--resume" not in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--estimator", "zero", "--option", "devcie=cuda"], "'zero' takes no option 'devcie'"),
        (
            ["--estimator", "rcnn", "--model", "m.json", "--option", "devcie=cuda"],
            "takes no option 'devcie' (it takes: device, model); did you mean 'device'?",
        ),
        (["--estimator", "oracle", "--model", "m.json"], "--model: estimator 'oracle' takes no"),
        (
            ["--estimator", "rcnn", "--model", "m.json", "--option", "device=cuda"],
            "--option device=cuda: CUDA is not available in this torch build",
        ),
        (
            ["--estimator", "zero", "--listen", "tcp/127.0.0.1:99999"],
            "port 99999 is not in 0..65535",
        ),
        (["--estimator", "zero", "--connect", "tcp/10.0.0.1:70000"], "port 70000 is not in"),
        (["--estimator", "zero", "--connect", "nowhere"], "is not of the form PROTO/HOST:PORT"),
    ],
    ids=[
        "unknown-key",
        "typo-of-device",
        "model-for-oracle",
        "cuda",
        "listen-port",
        "connect-port",
        "connect-form",
    ],
)
def test_serve_refuses_bad_options_and_endpoints_before_building(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str], no_cuda: None
) -> None:
    """An option key the estimator's factory does not read, a device torch cannot run on and
    an endpoint with a port beyond 65535 exit 2 naming what is wrong, before the estimator
    is built (m.json does not exist: loading it would fail otherwise) or a session opened."""
    assert cli.main(["serve", *argv]) == cli.EXIT_USAGE
    assert message in capsys.readouterr().err


def test_thread_counts_below_one_are_refused_at_parsing(capsys: pytest.CaptureFixture[str]) -> None:
    """serve --threads 0 or -3 is an argparse error (exit 2) naming --threads."""
    for n in ("0", "-3"):
        with pytest.raises(SystemExit) as stop:
            cli.main(["serve", "--estimator", "zero", "--threads", n])
        assert stop.value.code == 2
        assert f"argument --threads: must be >= 1, got {n}" in capsys.readouterr().err


def test_train_options_are_built_from_the_parsed_arguments_by_name() -> None:
    """`estimator train`'s options are generated from TrainOptions (`add_options`): every
    field is an option's dest, and a parsed command line gives the options it says."""
    import dataclasses
    from pathlib import Path

    from estimator.commands import train as train_command
    from estimator.training.options import TrainOptions

    parser = argparse.ArgumentParser()
    train_command._add_args(parser)
    argv = ["--data", "d", "--out", "m", "--case", "I", "--seed", "3", "--no-progress"]
    argv += ["--stored-state-share", "0.5", "--test-episodes", "a,b", "--epochs", "2"]
    argv += ["--train-preprocessing", "realtime", "--cache", "c"]
    args = parser.parse_args(argv)
    fields = {f.name for f in dataclasses.fields(TrainOptions)}
    assert fields <= set(vars(args)), fields - set(vars(args))
    opts = cli.options_from_args(TrainOptions, args)
    assert opts.data_dir == Path("d") and opts.case == "I" and opts.seed == 3
    assert opts.stored_state_share == 0.5 and opts.test_episodes == ("a", "b")
    assert opts.preprocessing == "realtime" and opts.cache_dir == Path("c")
    assert opts.progress is False and opts.stored_state is None  # not given: the preset's
    with pytest.raises(TypeError, match="no field bogus"):
        cli.options_from_args(TrainOptions, args, bogus=1)


def test_generated_options_keep_the_bounds_declared_once_on_the_config(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """An override option of `estimator train` takes its bounds and help from the plan's
    field it overrides (`LSTMStageConfig.stored_state_share`, [0, 1]): the command line
    refuses 1.5 in the words the config itself uses, and so does TrainOptions in code."""
    from pathlib import Path

    from estimator.commands import train as train_command
    from estimator.training.options import TrainOptions
    from estimator.training.presets import LSTMStageConfig

    parser = argparse.ArgumentParser()
    train_command._add_args(parser)
    base = ["--data", "d", "--out", "m"]
    for argv, said in (
        (["--stored-state-share", "1.5"], "argument --stored-state-share: must be <= 1.0, got 1.5"),
        (["--video-dropout", "1"], "argument --video-dropout: must be < 1.0, got 1.0"),
        (["--seed", "-1"], "argument --seed: must be >= 0, got -1"),
        (["--test-fraction", "x"], "argument --test-fraction: must be a number, got 'x'"),
        (["--lstm-iterations", "0"], "argument --lstm-iterations: must be >= 1, got 0"),
        (["--case", "IV"], "argument --case: invalid choice: 'IV'"),
    ):
        with pytest.raises(SystemExit):
            parser.parse_args(base + argv)
        assert said in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parser.parse_args(["--out", "m"])  # --data has no default: required
    assert "the following arguments are required: --data" in capsys.readouterr().err
    with pytest.raises(ValueError, match=r"^stored_state_share: must be <= 1.0, got 1.5"):
        TrainOptions(Path("d"), Path("m"), stored_state_share=1.5)
    with pytest.raises(ValueError, match=r"^lstm.stored_state_share: must be <= 1.0, got 1.5"):
        LSTMStageConfig(0.1, 8, 0.75, epochs=1, stored_state_share=1.5)
    help_text = " ".join(parser.format_help().split())  # unwrapped
    assert "the share of windows that start from their stored state" in help_text
    assert "(default: the preset's, 1.0)" in help_text
