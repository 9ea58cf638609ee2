"""`estimator` command line: one subcommand per verb, registered in `COMMANDS`.

Built in: `serve` (host an estimator in a zenoh session: the service's child process, whose
code is `estimator.transport.serve`) and `list`. Other verbs (`train`, `evaluate`, `inspect`,
`experiments`, ...) live in their own modules under `estimator/commands/`; each calls
`register_command(name, add_args, run, help)` at import, and `main` imports every module of
that package before parsing, so adding a verb never means editing this file.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import os
import pkgutil
import sys
import typing
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple, TypeVar

T = TypeVar("T")

#: Exit codes of every command (`estimator serve` also exits with
#: `transport.protocol.EXIT_OPEN_FAILED`, which the client reads).
EXIT_OK = 0
EXIT_USAGE = 2  # bad arguments, unknown estimator


class Command(NamedTuple):
    """A subcommand: how to add its arguments and what to run; `run` returns the exit code."""

    add_args: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]
    help: str


#: Subcommand name -> Command. Extend with `register_command`.
COMMANDS: dict[str, Command] = {}


def register_command(
    name: str,
    add_args: Callable[[argparse.ArgumentParser], None],
    run: Callable[[argparse.Namespace], int],
    help: str = "",
) -> None:
    """Add a subcommand `estimator NAME`; `help` is its one-line summary in `estimator --help`."""
    if name in COMMANDS and COMMANDS[name].run is not run:
        raise ValueError(f"command {name!r} is already registered")
    COMMANDS[name] = Command(add_args, run, help)


def _load_command_modules() -> None:
    try:
        package = importlib.import_module("estimator.commands")
    except ModuleNotFoundError as e:
        if e.name != "estimator.commands":
            raise
        return
    for info in pkgutil.iter_modules(package.__path__, prefix="estimator.commands."):
        importlib.import_module(info.name)


# --------------------------------------------------------------------------- argument types


def _integer(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def non_negative_int(text: str) -> int:
    """argparse type: an integer >= 0 (seeds: numpy's generators take no negative ones)."""
    value = _integer(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1 (threads, counts)."""
    value = _integer(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0 (durations)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not (value > 0.0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def options_from_args(cls: type[T], args: argparse.Namespace, **given: Any) -> T:
    """Options dataclass `cls` from parsed arguments, without copying them one by one: each
    field takes the argument of its name (an option's dest), `given` the fields whose
    argument is named or shaped otherwise; a field with neither keeps its default.

    Raises:
        TypeError: `given` names a field `cls` lacks.
    """
    names = {f.name for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    unknown = sorted(set(given) - names)
    if unknown:
        raise TypeError(f"{cls.__name__} has no field {', '.join(unknown)}")
    values = {n: getattr(args, n) for n in names if hasattr(args, n)}
    values.update(given)
    return cls(**values)


def _checked(kind: type, meta: Mapping[str, Any]) -> Callable[[str], Any]:
    """argparse type: `text` read as `kind` (int, float, str, Path) and held to the field's
    bounds (`robots.config.check_bounds`), so the command line refuses what the option
    dataclass would, in the same words."""
    from robots.config import ConfigError, check_bounds

    def parse(text: str) -> Any:
        if kind is int:
            value: Any = _integer(text)
        elif kind is float:
            try:
                value = float(text)
            except ValueError:
                raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
            if value != value or value in (float("inf"), float("-inf")):
                raise argparse.ArgumentTypeError(f"must be finite, got {text}")
        else:
            value = kind(text)
        try:
            check_bounds("", "", value, {k: v for k, v in meta.items() if k != "choices"})
        except ConfigError as e:
            raise argparse.ArgumentTypeError(e.reason) from None
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its "invalid ... value" error
    return parse


def _plain_type(hint: Any) -> Any:
    """`X` of `X | None`."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    return args[0] if hint is not None and len(args) == 1 else hint


def add_options(parser: argparse.ArgumentParser, cls: type, skip: Sequence[str] = ()) -> None:
    """Add one command-line option per field of options dataclass `cls` that carries a
    ``help`` in its metadata (`robots.config.field`), so each option is declared once, on
    the dataclass: its default, its bounds and its help.

    The metadata keys read: ``help``; ``flag`` (default ``--name-with-dashes``); ``metavar``;
    ``parse`` (an argparse type, instead of the one made from the annotation and the bounds);
    ``choices``; ``group`` (the title of an argument group). A field without a default is a
    required option. A bool field is ``--flag`` when its default is False, ``--no-flag`` when
    True, and ``--flag/--no-flag`` when None (None: "not given"). The dest is the field's
    name, so `options_from_args` carries the parsed values across.
    """
    hints = typing.get_type_hints(cls)
    groups: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        meta = f.metadata
        if "help" not in meta or f.name in skip:
            continue
        target: Any = parser
        if "group" in meta:
            title = meta["group"]
            target = groups.get(title) or groups.setdefault(title, parser.add_argument_group(title))
        flag = meta.get("flag") or "--" + f.name.replace("_", "-")
        kwargs: dict[str, Any] = {"dest": f.name, "help": meta["help"]}
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if required:
            kwargs["required"] = True
        else:
            kwargs["default"] = f.default
        kind = _plain_type(hints[f.name])
        if kind is bool:
            if f.default is None:
                kwargs["action"] = argparse.BooleanOptionalAction
            elif f.default is True:
                kwargs["action"] = "store_false"
                flag = meta.get("flag") or "--no-" + f.name.replace("_", "-")
            else:
                kwargs["action"] = "store_true"
            target.add_argument(flag, **kwargs)
            continue
        if "metavar" in meta:
            kwargs["metavar"] = meta["metavar"]
        if "choices" in meta:
            kwargs["choices"] = meta["choices"]
        if "parse" in meta:
            kwargs["type"] = meta["parse"]
        elif kind in (int, float, str) or isinstance(kind, type):
            kwargs["type"] = _checked(kind, meta)
        target.add_argument(flag, **kwargs)


def torch_device(text: str) -> str:
    """argparse type: a torch device this torch build can run on (`checks.device_problem`)."""
    from estimator.torch_device import device_problem

    why = device_problem(text)
    if why is not None:
        raise argparse.ArgumentTypeError(f"{text!r}: {why}")
    return text


# --------------------------------------------------------------------------- serve
# The service's child process lives in estimator.transport.serve; imported when `serve` runs,
# so the other verbs do not load zenoh (and that module imports this one's argument types).


def _add_serve_args(p: argparse.ArgumentParser) -> None:
    from estimator.transport import serve

    serve.add_args(p)


def _run_serve(args: argparse.Namespace) -> int:
    from estimator.transport import serve

    return serve.run(args)


# --------------------------------------------------------------------------- list


def _add_list_args(p: argparse.ArgumentParser) -> None:
    pass


def describe_factory(factory: object) -> str:
    """First line of the factory's docstring (its class docstring), or ''."""
    doc = getattr(factory, "__doc__", None) or ""
    lines = doc.strip().splitlines()
    return lines[0].strip() if lines else ""


def _run_list(args: argparse.Namespace) -> int:
    from estimator import registry

    names = registry.available()
    width = max((len(n) for n in names), default=0)
    for name in names:
        # The factory, not an instance: building one to read its docstring could load a model.
        print(f"{name:<{width}}  {describe_factory(registry.factory(name))}")
    return EXIT_OK


register_command("serve", _add_serve_args, _run_serve, "host an estimator in a zenoh session")
register_command("list", _add_list_args, _run_list, "list registered estimators (incl. plugins)")


# --------------------------------------------------------------------------- main


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """The parser with every registered subcommand.

    With `selected`, only that subcommand's arguments are added (the others are listed with
    their help line): some verbs' arguments import torch, which `serve` must not pay for at
    every (re)start of a service.
    """
    _load_command_modules()
    parser = argparse.ArgumentParser(
        prog="estimator",
        description="Tool-tissue wrench estimators: host one behind zenoh, list, train, evaluate.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, cmd in COMMANDS.items():
        p = sub.add_parser(name, help=cmd.help, description=cmd.help)
        if selected is None or name == selected:
            cmd.add_args(p)
        p.set_defaults(_run=cmd.run)
    return parser


def _selected_command(argv: Sequence[str]) -> str | None:
    """The subcommand `argv` names (its first word not starting with '-'), if registered."""
    for word in argv:
        if not word.startswith("-"):
            return word if word in COMMANDS else None
    return None


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `estimator` console script; returns the exit code."""
    words = list(sys.argv[1:] if argv is None else argv)
    _load_command_modules()
    args = build_parser(_selected_command(words)).parse_args(words)
    try:
        return int(args._run(args))
    except KeyboardInterrupt:
        hint = ""
        if getattr(args, "command", None) == "train" and getattr(args, "case", "") != "armax":
            from estimator.model_info import run_dir_of

            run_dir = run_dir_of(args.out)
            hint = (
                f"; the run is in {run_dir}/: the same command with --resume goes on from its "
                "last checkpoint (or from the start, with the caches made so far)"
            )
        print(f"estimator: interrupted{hint}", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `estimator ... | head`: the reader left; stop quietly
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # no second error when Python flushes at exit
        return 141  # 128 + SIGPIPE, as a shell reports it


if __name__ == "__main__":
    # Run as `python -m estimator.cli`: use the importable module, where the command modules
    # in estimator/commands register themselves (not this __main__ copy).
    from estimator.cli import main as _main

    sys.exit(_main())
