"""Options defined once (bus/options.py): defaults, flags, checks and argv from one dataclass."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import pytest

from bus.options import (
    OptionError,
    add_option_flags,
    default_of,
    option,
    option_argv,
    option_flags,
    options_from_args,
)


@dataclass(frozen=True, slots=True, kw_only=True)
class _Opts:
    robot: int = option(0)  # no flag: the caller sets it
    timeout_s: float = option(1.0, "--timeout", "wait this long (s)", positive=True)
    retries: int = option(5, "--retries", "how often", minimum=1)
    mode: str = option("lockstep", "--mode", "how to run", choices=("lockstep", "free"))
    chaos: str | None = option(None, "--chaos", "a spec", metavar="SPEC")
    quiet: bool = option(False, "--quiet", "say less")


def _parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(exit_on_error=False)
    add_option_flags(p, _Opts)
    return p.parse_args(argv)


def test_defaults_come_from_the_dataclass_and_only_flagged_fields_are_flags() -> None:
    assert options_from_args(_Opts, _parse([]), robot=3) == _Opts(robot=3)
    assert option_flags(_Opts) == {
        "timeout_s": "--timeout",
        "retries": "--retries",
        "mode": "--mode",
        "chaos": "--chaos",
        "quiet": "--quiet",
    }
    help_text = argparse.ArgumentParser()
    add_option_flags(help_text, _Opts)
    assert "wait this long (s) (default 1.0)" in help_text.format_help()


def test_flags_parse_into_typed_values() -> None:
    argv = ["--timeout", "0.5", "--retries", "2", "--mode", "free", "--chaos", "x", "--quiet"]
    args = _parse(argv)
    opts = options_from_args(_Opts, args)
    assert opts == _Opts(timeout_s=0.5, retries=2, mode="free", chaos="x", quiet=True)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--timeout", "0"], "--timeout must be positive, got 0.0"),
        (["--timeout", "-2"], "--timeout must be positive, got -2.0"),
        (["--retries", "0"], "--retries must be at least 1, got 0"),
    ],
)
def test_a_bad_value_is_one_line_naming_the_flag(argv: list[str], message: str) -> None:
    with pytest.raises(OptionError) as err:
        options_from_args(_Opts, _parse(argv))
    assert str(err.value) == message


def test_argv_gives_back_the_same_options() -> None:
    opts = _Opts(timeout_s=0.25, mode="free", chaos="drop=0.1", quiet=True)
    argv = option_argv(opts)
    assert argv == ["--timeout", "0.25", "--mode", "free", "--chaos", "drop=0.1", "--quiet"]
    assert options_from_args(_Opts, _parse(argv)) == opts
    assert option_argv(_Opts()) == []
    assert option_argv(_Opts(), always=["mode"]) == ["--mode", "lockstep"]


def test_a_default_is_read_from_the_class_not_restated() -> None:
    assert default_of(_Opts, "timeout_s") == 1.0 and default_of(_Opts, "chaos") is None
    with pytest.raises(KeyError, match="no option 'speed'"):
        default_of(_Opts, "speed")


def test_the_launcher_and_the_cli_take_the_roles_defaults() -> None:
    """The team's flags come back from the roles' options: no default is restated."""
    from agents.options import RobotOptions
    from deploy.cli import build_parser
    from deploy.launcher import Team
    from deploy.scenario import build_scenario
    from deploy.team_config import TeamConfig
    from sim_world.world_core import WorldOptions

    config = TeamConfig(scenario=build_scenario("fig5", robots=2), out_dir=Path("/nonexistent"))
    robot, world = RobotOptions(), WorldOptions()
    assert (config.mode, config.step_period_s) == (robot.mode, robot.step_period_s)
    assert (config.strategy, config.corner_rule) == (robot.strategy, robot.corner_rule)
    assert config.tick_timeout_s == world.tick_timeout_s
    argv = {p.role: p.argv for p in Team(config).planned()}["world"]
    assert argv[argv.index("--mode") + 1] == "lockstep" and argv[argv.index("--robots") + 1] == "2"
    slow = Team(TeamConfig(scenario=config.scenario, out_dir=Path("/x"), tick_timeout_s=9.0))
    argv = {p.role: p.argv for p in slow.planned()}["world"]
    assert argv[argv.index("--tick-timeout") + 1] == "9.0"
    run = build_parser().parse_args(["run"])
    assert (run.mode, run.step_period, run.strategy) == (robot.mode, robot.step_period_s, "paper")
