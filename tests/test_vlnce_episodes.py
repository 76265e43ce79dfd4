"""Episode files: R2R-CE / RxR-CE round trips, gt discovery, filters and error messages
(docs/streamvln_facts.md, "Episode files")."""

import gzip
import json
import os

import pytest

from streamvln_jax.errors import UserError
from streamvln_jax.vlnce.episodes import Episode, load_episodes, write_r2r, write_rxr


def make_episode(i, **overrides):
    fields = dict(
        episode_id=str(i),
        trajectory_id=str(100 + i // 3),
        scene_id=f"gridworld/scene{i % 2}/scene{i % 2}.npz",
        start_position=[0.5 * i, 0.0, -1.0],
        start_rotation=[0.0, 0.7071067811865476, 0.0, 0.7071067811865476],
        goal_position=[3.0, 0.0, -4.5 - i],
        goal_radius=3.0,
        reference_path=[[0.5 * i, 0.0, -1.0], [2.0, 0.0, -2.0], [3.0, 0.0, -4.5 - i]],
        instruction=f"walk past the red sofa {i}",
        instruction_tokens=[3, 4, 5, 6, 7, 8],
        geodesic_distance=6.25 + i,
        gt_locations=[[0.5 * i, 0.0, -1.0], [0.5 * i, 0.0, -1.25], [3.0, 0.0, -4.5 - i]],
        gt_actions=[2, 1, 1, 0],
        gt_forward_steps=2,
        info={"geodesic_distance": 6.25 + i},
    )
    fields.update(overrides)
    return Episode(**fields)


def read_gz(path):
    with gzip.open(path, "rt") as f:
        return json.load(f)


def write_gz(path, payload):
    with gzip.open(path, "wt") as f:
        json.dump(payload, f)


def test_r2r_round_trip_with_gt_and_schema(tmp_path):
    episodes = [make_episode(i) for i in range(4)]
    words = ["<pad>", "<unk>", "walk", "past", "the", "red", "sofa", "0", "1"]
    ep_path, gt_path = write_r2r(tmp_path, "val_unseen", episodes, words)
    assert ep_path == os.path.join(tmp_path, "val_unseen", "val_unseen.json.gz")
    assert gt_path == os.path.join(tmp_path, "val_unseen", "val_unseen_gt.json.gz")

    raw = read_gz(ep_path)
    assert raw["instruction_vocab"]["word_list"] == words
    assert raw["instruction_vocab"]["UNK_INDEX"] == 1 and raw["instruction_vocab"]["PAD_INDEX"] == 0
    first = raw["episodes"][0]
    assert isinstance(first["episode_id"], int) and isinstance(first["trajectory_id"], int)
    assert set(first) == {"episode_id", "trajectory_id", "scene_id", "start_position", "start_rotation", "info",
                          "goals", "reference_path", "instruction", "start_room", "shortest_paths"}
    assert first["goals"] == [{"position": [3.0, 0.0, -4.5], "radius": 3.0}]
    assert set(first["instruction"]) == {"instruction_text", "instruction_tokens"}
    assert set(read_gz(gt_path)) == {"0", "1", "2", "3"}

    loaded = load_episodes(ep_path)  # gt discovered beside the file
    assert loaded == episodes


def test_r2r_without_gt_file_and_explicit_gt(tmp_path):
    episodes = [make_episode(i) for i in range(2)]
    ep_path, gt_path = write_r2r(tmp_path, "train", episodes, ["walk"])
    moved = str(tmp_path / "elsewhere_gt.json.gz")
    os.replace(gt_path, moved)
    plain = load_episodes(ep_path)
    assert all(e.gt_locations is None and e.gt_actions is None for e in plain)
    explicit = load_episodes(ep_path, gt_path=moved)
    assert explicit == episodes
    with pytest.raises(UserError, match="missing_gt.json.gz"):
        load_episodes(ep_path, gt_path=str(tmp_path / "missing_gt.json.gz"))


def rxr_episode(i, language, role="guide"):
    return make_episode(
        i, episode_id=f"52464{i}", trajectory_id=f"t{i}", geodesic_distance=None, info={"role": role},
        language=language, role=role, instruction_id=str(9000 + i), instruction_tokens=["walk", "past"],
        instruction_extra={"annotator_id": "a1", "edit_distance": 0.1,
                           "timed_instruction": [{"word": "walk", "start_time": 0.1, "end_time": 0.3}]},
    )


def test_rxr_round_trip_string_ids_no_vocab_and_filters(tmp_path):
    guides = [rxr_episode(i, lang) for i, lang in enumerate(["en-US", "hi-IN", "en-IN", "te-IN"])]
    followers = [rxr_episode(i + 10, "en-US", role="follower") for i in range(2)]
    g_path, g_gt = write_rxr(tmp_path, "val_seen", guides, role="guide")
    f_path, _ = write_rxr(tmp_path, "val_seen", followers, role="follower")
    assert g_path.endswith("val_seen/val_seen_guide.json.gz") and g_gt.endswith("val_seen_guide_gt.json.gz")
    raw = read_gz(g_path)
    assert "instruction_vocab" not in raw
    assert raw["episodes"][0]["episode_id"] == "524640" and raw["episodes"][0]["info"] == {"role": "guide"}

    assert load_episodes(g_path) == guides
    english = load_episodes(g_path, languages=["en-US", "en-IN"])
    assert [e.language for e in english] == ["en-US", "en-IN"]
    both = load_episodes(str(tmp_path / "val_seen" / "val_seen_{role}.json.gz"), roles=["guide", "follower"])
    assert both == guides + followers
    only_followers = load_episodes(f_path, roles=["follower"])
    assert only_followers == followers
    assert load_episodes(g_path, roles=["follower"]) == []


def test_rxr_gt_found_by_role_name(tmp_path):
    """A file named `{split}.json.gz` holding guide episodes finds `{split}_guide_gt.json.gz`."""
    episodes = [rxr_episode(0, "en-US")]
    g_path, g_gt = write_rxr(tmp_path, "val", episodes)
    plain = str(tmp_path / "val" / "val.json.gz")
    os.replace(g_path, plain)
    assert load_episodes(plain)[0].gt_locations == episodes[0].gt_locations


def test_leading_zero_ids_stay_strings(tmp_path):
    ep_path, _ = write_r2r(tmp_path, "s", [make_episode(0, episode_id="007")], [])
    assert read_gz(ep_path)["episodes"][0]["episode_id"] == "007"
    assert load_episodes(ep_path)[0].episode_id == "007"


def good_record():
    return {
        "episode_id": 5, "trajectory_id": 2, "scene_id": "mp3d/abc/abc.glb",
        "start_position": [0.0, 0.1, 0.0], "start_rotation": [0.0, 0.0, 0.0, 1.0],
        "goals": [{"position": [1.0, 0.1, -2.0], "radius": 3.0}],
        "reference_path": [[0.0, 0.1, 0.0], [1.0, 0.1, -2.0]],
        "instruction": {"instruction_text": "go", "instruction_tokens": [1]},
        "info": {"geodesic_distance": 2.2},
    }


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda r: r.pop("scene_id"), r"episode 5: field 'scene_id' is missing"),
        (lambda r: r.update(start_position=[0.0, 1.0]), r"episode 5: field 'start_position' must be 3"),
        (lambda r: r.update(start_rotation=[0, 0, "x", 1]), r"field 'start_rotation' must be 4"),
        (lambda r: r.update(goals=[]), r"field 'goals' must be a non-empty list"),
        (lambda r: r["goals"][0].pop("position"), r"field 'goals\[0\].position' is missing"),
        (lambda r: r.update(reference_path=[[0, 0, 0], [1, 2]]), r"field 'reference_path\[1\]' must be 3"),
        (lambda r: r["instruction"].pop("instruction_text"), r"field 'instruction.instruction_text' is missing"),
        (lambda r: r.update(episode_id=1.5), r"field 'episode_id' must be an int or a string"),
        (lambda r: r["info"].update(geodesic_distance="far"), r"field 'info.geodesic_distance' must be a number"),
    ],
)
def test_bad_episode_fields_name_file_episode_and_field(tmp_path, mutate, message):
    record = good_record()
    mutate(record)
    path = str(tmp_path / "bad.json.gz")
    write_gz(path, {"episodes": [record], "instruction_vocab": {"word_list": []}})
    with pytest.raises(UserError, match=message) as err:
        load_episodes(path)
    assert "bad.json.gz" in str(err.value)


def test_bad_files(tmp_path):
    with pytest.raises(UserError, match="nope.json.gz: episode file not found"):
        load_episodes(str(tmp_path / "nope.json.gz"))
    broken = tmp_path / "broken.json.gz"
    broken.write_bytes(gzip.compress(b"{not json"))
    with pytest.raises(UserError, match="broken.json.gz: cannot read JSON"):
        load_episodes(str(broken))
    no_list = str(tmp_path / "nolist.json.gz")
    write_gz(no_list, {"eps": []})
    with pytest.raises(UserError, match="nolist.json.gz: expected a top-level object with an 'episodes' list"):
        load_episodes(no_list)
    dup = str(tmp_path / "dup.json.gz")
    write_gz(dup, {"episodes": [good_record(), good_record()]})
    with pytest.raises(UserError, match="dup.json.gz: episode id '5' appears twice"):
        load_episodes(dup)
    bad_gt = str(tmp_path / "ok.json.gz")
    write_gz(bad_gt, {"episodes": [good_record()]})
    write_gz(str(tmp_path / "ok_gt.json.gz"), {"5": {"actions": [0]}})
    with pytest.raises(UserError, match="ok_gt.json.gz: episode '5': field 'locations' is missing"):
        load_episodes(bad_gt)


def test_plain_json_and_r2r_int_ids_cast(tmp_path):
    path = tmp_path / "plain.json"
    path.write_text(json.dumps({"episodes": [good_record()], "instruction_vocab": {"word_list": ["go"]}}))
    (episode,) = load_episodes(str(path))
    assert episode.episode_id == "5" and episode.trajectory_id == "2"
    assert episode.geodesic_distance == 2.2 and episode.language is None and episode.role is None
    assert episode.scene_name == "abc"
