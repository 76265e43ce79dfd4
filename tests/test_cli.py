"""One command-line vocabulary: every subcommand's parser (and the Habitat worker's) against the README's
"Command-line conventions" table, built in this process (no subprocess per subcommand), and the exit codes."""

import argparse
import re
from pathlib import Path

import pytest

from streamvln_jax import cli
from streamvln_jax.client import habitat_worker

README = Path(__file__).resolve().parents[1] / "README.md"
WORKER = "worker"
# Spellings the vocabulary replaced: none may come back, in any command.
RETIRED = {"--quiet": "--no-progress", "--set": "positional KEY=VALUE", "--max-episodes": "--limit"}
POSITIONAL = {"KEY=VALUE": "overrides", "SRC": "src", "DST": "dst"}


def conventions() -> dict:
    """flag (an option string, or a positional's dest) -> the set of commands the README's table names."""
    section = README.read_text(encoding="utf-8").split("### Command-line conventions", 1)[1].split("\nExit codes")[0]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]
        if len(cells) != 3 or not cells[0].startswith("`"):
            continue
        commands = {c.strip() for c in re.sub(r"\s*\([^)]*\)", "", cells[2]).split(",")}
        for flag in re.findall(r"`([^`]+)`", cells[0]):
            name = flag.split()[0]
            rows[POSITIONAL.get(name, name)] = commands
    return rows


@pytest.fixture(scope="module")
def parsers() -> dict:
    _, _, subcommands = cli.build_parser()
    return {**subcommands, WORKER: habitat_worker.build_parser(("gridworld",))}


def actions(parser: argparse.ArgumentParser) -> dict:
    return {(a.option_strings[0] if a.option_strings else a.dest): a for a in parser._actions
            if not isinstance(a, argparse._HelpAction)}


def test_every_shared_flag_is_in_the_table_with_exactly_its_commands(parsers):
    table = conventions()
    assert set().union(*table.values()) <= set(parsers), "the table names a command that does not exist"
    users = {}
    for command, parser in parsers.items():
        for flag in actions(parser):
            users.setdefault(flag, set()).add(command)
    shared = {flag: commands for flag, commands in users.items() if len(commands) > 1}
    assert sorted(set(shared) - set(table)) == [], "flags two commands share that the README's table lacks"
    assert {flag: users.get(flag, set()) for flag in table} == table


def test_every_command_has_a_help_listing_its_flags(parsers):
    top, _, _ = cli.build_parser()
    assert all(name in top.format_help() for name in cli.SUBCOMMANDS)  # `streamvln-jax --help` lists them
    for command, parser in parsers.items():
        text = parser.format_help()
        assert all(flag in text for flag in actions(parser) if flag.startswith("--")), command


def test_no_command_spells_a_convention_another_way(parsers):
    for command, parser in parsers.items():
        for flag in actions(parser):
            assert flag not in RETIRED, f"{command}: {flag} is spelled {RETIRED[flag]} in every command"


def test_each_flag_takes_the_same_kind_of_value_everywhere(parsers):
    for command, parser in parsers.items():
        flags = actions(parser)
        if "overrides" in flags:
            assert flags["overrides"].nargs == "*" and flags["overrides"].metavar.upper() == "KEY=VALUE", command
        for switch in ("--no-progress", "--overwrite"):
            if switch in flags:
                assert isinstance(flags[switch], argparse._StoreTrueAction), (command, switch)
        if "--limit" in flags:
            assert flags["--limit"].type is int, command
        for path_flag in ("--scenes", "--out", "--episodes", "--config"):
            if path_flag in flags:
                assert flags[path_flag].type is None and flags[path_flag].nargs is None, (command, path_flag)


def test_overrides_go_anywhere_among_the_options(parsers):
    args = parsers[WORKER].parse_intermixed_args(["--episodes", "e.json.gz", "sim.max_steps=3", "--limit", "2",
                                                  "sim.seed=1", "--no-progress"])
    assert args.overrides == ["sim.max_steps=3", "sim.seed=1"] and args.limit == 2 and args.no_progress
    args = parsers["eval"].parse_intermixed_args(["--policy", "random", "agent.pruning=none", "--episodes", "e",
                                                  "--limit", "2"])
    assert args.overrides == ["agent.pruning=none"] and args.limit == 2


def test_a_user_error_exits_2_with_one_line_in_every_command(tmp_path, capsys):
    assert cli.main(["make-episodes", "--out", str(tmp_path / "gw"), "--num-scenes", "0"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "error: --num-scenes and --episodes-per-scene must be at least 1"]
    assert habitat_worker.main(["--merge", "--out", str(tmp_path / "missing")]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [f"error: {tmp_path / 'missing'}: no such results folder"]
