"""Nothing silently wrong, run as users run it (the CLI): a results folder names its producer and refuses
another one (--overwrite moves the old results aside), a summary says how many new episodes it covers and is
strict JSON, `--no-refill` with window-start lanes runs every episode to its step limit, eval records say when
an instruction was cut, key=value overrides go anywhere among the options, and a second collection into a
folder being written is refused naming the first's pid and host."""

import json
import os
import socket
import subprocess
import sys

import pytest

from eval_helpers import assert_ran_to_the_end, checkpoint, episodes_path
from streamvln_jax import cli
from streamvln_jax.vlnce.episodes import load_episodes

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def strict_json(path):
    """The file's JSON; NaN or Infinity (not JSON) fails the test."""
    with open(path) as f:
        return json.loads(f.read(), parse_constant=lambda word: pytest.fail(f"{path}: {word} is not JSON"))


def records(out):
    with open(os.path.join(out, "results.jsonl")) as f:
        return [json.loads(line) for line in f]


def test_another_producer_is_refused_overwrite_moves_the_old_results_aside(tmp_path, capsys):
    """The random policy with two seeds: two producers, one compiled program."""
    out = str(tmp_path / "eval")
    base = ["eval", "--episodes", episodes_path(), "--out", out, "--batch", "4", "--no-progress", "--no-refill",
            "--policy", "random", "sim.max_steps=40"]
    assert cli.main([*base, "--limit", "2"]) == 0
    assert cli.main([*base, "--seed", "1"]) == 2
    err = capsys.readouterr().err
    assert "holds the results of another run (policy random); this run differs in seed (0 there, 1 now)" in err
    assert "--overwrite" in err
    assert len(records(out)) == 2 and strict_json(os.path.join(out, "summary.json"))["producer"]["seed"] == 0

    assert cli.main([*base, "--seed", "1", "--overwrite"]) == 0
    assert f"moved the old results of {out} to {out}.old-1" in capsys.readouterr().out
    assert len(records(out + ".old-1")) == 2  # moved, not deleted
    summary = strict_json(os.path.join(out, "summary.json"))
    assert (summary["policy"], summary["episodes"], summary["evaluated_now"]) == ("random", 4, 4)
    assert summary["producer"]["seed"] == 1 and summary["producer"]["config"]["sim"]["max_steps"] == 40
    assert "note" not in summary

    assert cli.main([*base, "--seed", "1"]) == 0  # the same producer resumes
    note = f"no new episodes (4 asked for, 4 of them already in {out}): the means are of the 4 records there"
    assert note in capsys.readouterr().out
    assert strict_json(os.path.join(out, "summary.json"))["note"] == note

    provenance = os.path.join(out, "provenance.json")  # as an older version wrote it: no sim.agent_radius yet
    record = strict_json(provenance)
    del record["producer"]["config"]["sim"]["agent_radius"]
    with open(provenance, "w") as f:
        json.dump(record, f)
    assert cli.main([*base, "--seed", "1"]) == 0  # the setting it lacks is the default that run used
    assert cli.main([*base, "--seed", "1", "sim.agent_radius=0.18"]) == 2
    assert "sim.agent_radius (0.1 there, 0.18 now)" in capsys.readouterr().err


def test_a_summary_over_no_episodes_is_strict_json_and_counts_its_undefined_values(tmp_path):
    out = str(tmp_path / "none")
    assert cli.main(["eval", "--episodes", episodes_path(), "--out", out, "--policy", "oracle", "--limit", "0",
                     "--no-progress"]) == 0
    summary = strict_json(os.path.join(out, "summary.json"))
    assert summary["episodes"] == 0 and summary["success"] is None and summary["undefined_values"] == 9
    assert summary["note"].startswith("no new episodes")


def test_no_refill_with_lanes_runs_each_episode_to_its_step_limit_and_records_cut_instructions(tmp_path):
    """A checkpoint that never STOPs: every episode must run to sim.max_steps, also with one window-start lane,
    where a fixed scan that let rows wait for the lane would leave them short of it (eval runs the scan without
    lanes). The overrides come after the options."""
    out = str(tmp_path / "lanes")
    assert cli.main(["eval", "--policy", checkpoint(True), "--episodes", episodes_path(), "--out", out,
                     "--no-refill", "agent.start_lanes=[1]", "--batch", "4", "sim.max_steps=12", "--no-progress",
                     "agent.max_instruction_tokens=8"]) == 0
    got = records(out)
    assert len(got) == 4 and [r["steps"] for r in got] == [12] * 4
    assert_ran_to_the_end(got, 12)
    from streamvln_jax.text.tokenizer import load_tokenizer

    tokenizer = load_tokenizer(checkpoint(True))
    long = {e.episode_id for e in load_episodes(episodes_path())
            if len(tokenizer.encode(e.instruction, add_special_tokens=False)) > 8}
    assert long and {r["episode_id"] for r in got if r.get("instruction_truncated")} == long


def test_override_errors_show_the_subcommands_usage(capsys):
    with pytest.raises(SystemExit):
        cli.main(["train", "--no-progress", "train.steps=3", "--bogus"])
    assert "usage: streamvln-jax train" in capsys.readouterr().err


def test_a_second_collect_into_a_folder_being_written_is_refused_naming_the_holder(tmp_path, capsys):
    out = tmp_path / "trajectories"
    hold = ("import sys, time\nfrom streamvln_jax.vlnce.files import FolderLock\n"
            "lock = FolderLock(sys.argv[1])\nassert lock.acquire()\nprint('held', flush=True)\ntime.sleep(120)")
    holder = subprocess.Popen([sys.executable, "-c", hold, str(out / "collect.lock")], stdout=subprocess.PIPE,
                              text=True, cwd=ROOT, env=dict(os.environ, PYTHONPATH=ROOT))
    try:
        assert holder.stdout.readline().strip() == "held"
        code = cli.main(["collect", "--episodes", episodes_path(), "--out", str(out), "--limit", "1",
                         "--no-progress"])
        assert code == 2
        assert f"is being written by pid {holder.pid} on {socket.gethostname()}" in capsys.readouterr().err
    finally:
        holder.kill()
        holder.wait()
    assert not os.path.exists(out / "annotations.json")
