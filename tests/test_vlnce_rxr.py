"""RxR-CE: the reader's role and language filters as the worker applies them, the simulator presets of the two
ways RxR-CE is run (the worker's and GridWorld-CE's agree), and Hindi / Telugu instructions through the real Qwen2
tokenizer: their length in tokens measured against the agent's instruction budget, cut and flagged above it."""

from pathlib import Path
from types import SimpleNamespace

import pytest

from streamvln_jax.agent.prompts import make_layout
from streamvln_jax.agent.streaming import StreamingAgent
from streamvln_jax.client import habitat_worker as worker
from streamvln_jax.config import AgentConfig, load_config
from streamvln_jax.errors import UserError
from streamvln_jax.vlnce.episodes import RXR_LANGUAGES, Episode, write_rxr
from streamvln_jax.text.tokenizer import build_qwen2_tokenizer

REPO = Path(__file__).resolve().parents[1]
# Written for this test (not RxR's own text): one instruction in English and as Hindi and Telugu speakers would say it.
ENGLISH = ("You are in a bedroom. Turn left and leave through the door. Walk straight down the hallway, turn right "
           "at the stairs and enter the kitchen. Stop next to the table.")
HINDI = ("आप एक बेडरूम में खड़े हैं। अपनी बाईं ओर मुड़ें और दरवाज़े से बाहर निकलें। गलियारे में सीधे चलें, सीढ़ियों के "
         "पास दाईं ओर मुड़ें और रसोई में जाएँ। मेज़ के पास रुक जाएँ।")
TELUGU = ("మీరు పడకగదిలో ఉన్నారు. ఎడమవైపుకు తిరిగి తలుపు నుండి బయటకు వెళ్ళండి. హాలులో నేరుగా నడవండి, మెట్ల దగ్గర "
          "కుడివైపుకు తిరిగి వంటగదిలోకి వెళ్ళండి. బల్ల దగ్గర ఆగండి.")


def rxr_episode(i, language, text="walk to the door"):
    return Episode(episode_id=f"7{i:05d}", trajectory_id=f"t{i}", scene_id="mp3d/s/s.glb",
                   start_position=[0.0, 0.0, 0.0], start_rotation=[0.0, 0.0, 0.0, 1.0], goal_position=[1.0, 0.0, 0.0],
                   goal_radius=3.0, reference_path=[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], instruction=text,
                   language=language, instruction_id=str(500 + i))


def loaded(args):
    return worker._load_episodes(worker.build_parser().parse_args(args))


def test_the_worker_reads_the_guide_role_by_default_and_filters_languages(tmp_path):
    guides = [rxr_episode(i, lang) for i, lang in enumerate(RXR_LANGUAGES)]
    followers = [rxr_episode(10 + i, lang) for i, lang in enumerate(RXR_LANGUAGES)]
    write_rxr(tmp_path, "val_unseen", guides, role="guide")
    path, _ = write_rxr(tmp_path, "val_unseen", followers, role="follower")
    pattern = str(tmp_path / "{split}" / "{split}_{role}.json.gz")
    assert [e.role for e in loaded(["--episodes", pattern])] == ["guide"] * 4
    with pytest.raises(UserError, match="no episodes.*guide role only unless --roles"):  # a follower file
        loaded(["--episodes", path])
    assert len(loaded(["--episodes", path, "--roles", "follower"])) == 4
    indic = loaded(["--episodes", pattern, "--roles", "guide,follower", "--languages", "hi-IN,te-IN"])
    assert sorted((e.role, e.language) for e in indic) == [("follower", "hi-IN"), ("follower", "te-IN"),
                                                           ("guide", "hi-IN"), ("guide", "te-IN")]
    with pytest.raises(UserError, match="unknown RxR language.*en-UK: choose from en-US, en-IN, hi-IN, te-IN"):
        loaded(["--episodes", pattern, "--languages", "en-US,en-UK"])


def test_the_gridworld_presets_are_the_workers_settings():
    for preset, name in (("rxr_streamvln", "streamvln"), ("rxr_habitat", "rxr-habitat")):
        sim = load_config(str(REPO / "configs" / "sim" / f"{preset}.yaml")).sim
        s = worker.SETTINGS[name]
        assert (sim.height, sim.width, sim.hfov, sim.forward_step, sim.turn_angle, sim.max_steps,
                sim.success_distance, sim.allow_sliding, sim.camera_height, sim.agent_radius, sim.min_depth,
                sim.max_depth) == \
            (s["height"], s["width"], s["hfov"], s["forward_step_size"], s["turn_angle"], s["max_episode_steps"],
             s["success_distance"], s["allow_sliding"], s["camera_height"], s["agent_radius"], s["min_depth"],
             s["max_depth"]), preset


@pytest.fixture(scope="module")
def qwen2():
    return build_qwen2_tokenizer(REPO / "tests/data/qwen2_tokenizer/vocab.json",
                                 REPO / "tests/data/qwen2_tokenizer/merges.txt")


def fit(tokenizer, text, config=AgentConfig()):
    """StreamingAgent.fit_instruction with the real tokenizer and the default agent's prompt layout (the
    method reads only these; no model is built)."""
    layout = make_layout(tokenizer, config.prompt_style, config.max_instruction_tokens)
    return StreamingAgent.fit_instruction(SimpleNamespace(tokenizer=tokenizer, static=SimpleNamespace(
        layout=layout, agent=config)), text)


def test_hindi_and_telugu_instructions_fit_the_budget_or_are_cut_and_flagged(qwen2):
    budget = AgentConfig().max_instruction_tokens
    measured = {"english": (len(qwen2.encode(ENGLISH, add_special_tokens=False)), len(ENGLISH.split()))}
    for name, text in (("hindi", HINDI), ("telugu", TELUGU)):
        ids = qwen2.encode(text, add_special_tokens=False)
        assert qwen2.decode(ids) == text  # byte-level BPE: every script round-trips
        words = len(text.split())
        measured[name] = (len(ids), words)
        assert fit(qwen2, text) == (text, False)  # one RxR-sized sentence group fits the default budget
        long_text = " ".join([text] * 8)  # RxR guide instructions run to well over 100 words
        cut, truncated = fit(qwen2, long_text)
        assert truncated and long_text.startswith(cut) and "\ufffd" not in cut  # cut on a character boundary
        assert budget - 8 <= len(qwen2.encode(cut, add_special_tokens=False)) <= budget
    # (tokens, words) of the same instruction; docs/habitat_evaluation.md, "RxR-CE" quotes them
    assert measured == {"english": (36, 31), "hindi": (163, 34), "telugu": (221, 21)}
