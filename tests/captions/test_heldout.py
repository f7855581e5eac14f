"""The held-out paraphrased instructions: stored as built, disjoint from training, parsed to the same objects."""
import json
import re
from pathlib import Path

import pytest
from torchrl.envs import Compose, TransformedEnv

from talker_rl.captions import (HELDOUT_INSTRUCTIONS_FILE, HeldoutInstructions, Lexicon, build_heldout_instructions,
                                heldout_instruction, load_heldout_instructions)
from talker_rl.captions._heldout import FUNCTION_WORDS, instruction_form
from talker_rl.testing import PointTabletopEnv
from talker_rl.tools import parse_instruction
from talker_rl.transforms import EpisodeSeed, InstructionParser

PACKAGE = Path(__file__).resolve().parents[2] / "talker_rl"
# what training reads or renders: the env instructions (their templates live in the env modules) and the
# caption engine (lexicon tables, realiser templates, the offline paraphrase prompts); every word of their
# source counts, docstrings included, so the check is stricter than the rendered vocabulary
TRAINING_SOURCES = [*PACKAGE.glob("envs/*.py"), *PACKAGE.glob("testing/*.py"),
                    *(PACKAGE / "captions" / name for name in ("_lexicon.py", "_realiser.py", "_paraphrase.py",
                                                              "_parser.py", "_tuple.py"))]
ENV_INSTRUCTIONS = {  # one instruction of each form, as the envs write them
    "pick up the red cube": ["red cube"],
    "stack the red cube on the green cube": ["red cube", "green cube"],
    "place the cereal box in the bin": ["cereal box", "bin"],
    "put the red can in the white bowl": ["red can", "white bowl"],
    "put the blue cube on the green can": ["blue cube", "green can"],
}


def _words(text):
    return set(re.findall(r"[a-z]+", text.lower()))


def _training_vocabulary():
    vocabulary = set()
    for path in TRAINING_SOURCES:
        vocabulary |= _words(path.read_text())
    lexicon = Lexicon()
    for value in vars(lexicon).values():
        vocabulary |= _words(repr(value))  # the tables as loaded (extensions included)
    return vocabulary


def test_the_stored_set_is_the_built_one():
    stored = json.loads(HELDOUT_INSTRUCTIONS_FILE.read_text())
    assert stored == build_heldout_instructions() == load_heldout_instructions()
    assert {form: len(t) for form, t in stored["forms"].items()} == {"pick": 10, "into": 7, "onto": 7}


def test_no_held_out_word_is_used_in_training():
    vocabulary = _training_vocabulary()
    # the vocabulary is the right one: the env verbs and the caption words are in it
    assert {"pick", "up", "stack", "place", "put", "left", "gripper", "located", "cube"} <= vocabulary
    held_out = set()
    for templates in load_heldout_instructions()["forms"].values():
        for template in templates:
            held_out |= _words(template.replace("{object}", "").replace("{receptacle}", "")) - set(FUNCTION_WORDS)
    assert len(held_out) == 10 + 7 + 7 - 1  # the verbs ("ferry" serves two forms)
    assert held_out & vocabulary == set()


@pytest.mark.parametrize("instruction", sorted(ENV_INSTRUCTIONS))
def test_the_parser_finds_the_same_objects(instruction):
    form, _ = instruction_form(instruction)
    templates = load_heldout_instructions()["forms"][form]
    paraphrases = {heldout_instruction(instruction, draw) for draw in range(len(templates))}
    assert len(paraphrases) == len(templates) and instruction not in paraphrases
    for paraphrase in paraphrases:
        assert parse_instruction(paraphrase) == parse_instruction(instruction) == ENV_INSTRUCTIONS[instruction]


def test_bad_instructions_and_files(tmp_path):
    with pytest.raises(ValueError, match=r"no held-out paraphrases for the instruction 'open the drawer': .*"
                                         r"instructions='env'"):
        heldout_instruction("open the drawer", 0)
    with pytest.raises(FileNotFoundError, match=r"held-out instruction set .*nothing.json' does not exist"):
        load_heldout_instructions(tmp_path / "nothing.json")
    (tmp_path / "bad.json").write_text(json.dumps({"forms": {"pick": ["hoist the {object}"]}}))
    with pytest.raises(ValueError, match=r"is not a held-out instruction set .*\['into', 'onto', 'pick'\]"):
        HeldoutInstructions(path=tmp_path / "bad.json")
    with pytest.raises(TypeError, match="seed must be an int, got str"):
        HeldoutInstructions(seed="0")
    env = TransformedEnv(PointTabletopEnv(image_size=32), HeldoutInstructions())
    with pytest.raises(KeyError, match=r"HeldoutInstructions: required key .*episode_seed"):
        env.reset()


def test_transform_is_seeded_and_keeps_one_paraphrase_per_episode():
    def episode(seed):
        env = TransformedEnv(PointTabletopEnv(image_size=32),
                             Compose(EpisodeSeed(), HeldoutInstructions(), InstructionParser(max_objects=2)))
        env.set_seed(seed)
        rollout = env.rollout(4)
        assert len(set(rollout["language_instruction"])) == 1  # one paraphrase per episode
        assert all(q == ["red cube", ""] for q in rollout.get("object_queries").tolist())
        return rollout["language_instruction"][0]

    drawn = [episode(seed) for seed in range(8)]
    assert drawn == [episode(seed) for seed in range(8)]  # seeded
    templates = {heldout_instruction("pick up the red cube", k) for k in range(10)}
    assert set(drawn) <= templates and len(set(drawn)) >= 3  # episodes draw different paraphrases
