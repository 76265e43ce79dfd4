"""The quickstart pipeline at a small size: every stage produces its files and the table has every row."""

import argparse
import json
import os

from streamvln_jax import quickstart


def test_quickstart_small_end_to_end(tmp_path, capsys):
    out = tmp_path / "qs"
    args = argparse.Namespace(out=str(out), size="small", config=None, seed=0, overrides=[])
    assert quickstart.run(args) == 0
    for path in ("data/episodes/train/train.json.gz", "data/episodes/val_unseen/val_unseen.json.gz",
                 "tokenizer/tokenizer.json", "trajectories/annotations.json", "untrained/model.yaml",
                 "train/model.yaml", "train/metrics.jsonl", "train/loss.png", "results.md", "quickstart.json"):
        assert (out / path).exists(), path
    report = json.loads((out / "quickstart.json").read_text())
    assert [r["policy"] for r in report["rows"]] == ["random", "untrained model", "trained model", "oracle"]
    assert all(r["episodes"] == report["val_episodes"] > 0 for r in report["rows"])
    assert report["video"] and os.path.exists(report["video"])
    table = capsys.readouterr().out
    for label in ("random", "untrained model", "trained model", "oracle", "NE (m)", "nDTW"):
        assert label in table
    # A second run reuses every stage and reproduces the same table.
    assert quickstart.run(args) == 0
    again = json.loads((out / "quickstart.json").read_text())
    assert again["rows"] == report["rows"]
