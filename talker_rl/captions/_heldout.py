"""Held-out paraphrased instructions: the diversity study's "paraphrased instructions" column.

The set is built once by :func:`build_heldout_instructions` and stored in
``talker_rl/captions/assets/heldout_instructions.json`` (regenerate with
``python -m talker_rl.captions._heldout``); nothing in training reads it. Each
entry is an instruction template for one *form* of the env instructions:

* ``"pick"``: ``pick up the {object}`` (robosuite Lift, the point env);
* ``"into"``: ``put / place the {object} in the {receptacle}`` (PickPlace, G1 pick-place / pick-named);
* ``"onto"``: ``put / stack the {object} on the {receptacle}`` (Stack, G1 stack-named).

The templates keep the env's object phrases verbatim (so
:class:`~talker_rl.transforms.InstructionParser` finds the same object
queries, and the evidence is the same) and change everything else: their verbs
are synonyms that neither the env instructions nor the caption engine's
tables and templates ever use (``tests/captions/test_heldout.py`` checks
this against the source of those modules); only the function words of
:data:`FUNCTION_WORDS` are shared.

:class:`HeldoutInstructions` replaces the env's instruction, at reset and at
every step, with a seeded draw from the templates of its form.
"""
from __future__ import annotations

import json
import re
from functools import lru_cache
from pathlib import Path

from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from talker_rl import schema

__all__ = [
    "HELDOUT_INSTRUCTIONS_FILE",
    "FUNCTION_WORDS",
    "build_heldout_instructions",
    "load_heldout_instructions",
    "instruction_form",
    "heldout_instruction",
    "HeldoutInstructions",
]

#: The stored set (written by :func:`build_heldout_instructions`, read by :func:`load_heldout_instructions`).
HELDOUT_INSTRUCTIONS_FILE = Path(__file__).parent / "assets" / "heldout_instructions.json"

#: Words the templates share with training: the article and the two prepositions the parser needs.
FUNCTION_WORDS = ("the", "into", "onto")

# The env instruction forms, matched on the lowercased instruction (object phrases kept verbatim).
_FORMS = {
    "pick": re.compile(r"^(?:pick up|lift|grasp) the (?P<object>.+)$"),
    "into": re.compile(r"^(?:put|place|drop) the (?P<object>.+?) in the (?P<receptacle>.+)$"),
    "onto": re.compile(r"^(?:put|place|stack) the (?P<object>.+?) on the (?P<receptacle>.+)$"),
}

# Verbs of the held-out set, per form: synonyms no training source uses.
_VERBS = {
    "pick": ("hoist", "elevate", "nab", "snag", "heft", "scoop", "uplift", "seize", "clutch", "snatch"),
    "into": ("deposit", "stash", "tuck", "plop", "chuck", "lob", "ferry"),
    "onto": ("perch", "plonk", "heap", "pile", "balance", "plunk", "ferry"),
}


def build_heldout_instructions() -> dict:
    """The held-out set: ``{"forms": {form: [template, ...]}, "function_words": [...], ...}``.

    Deterministic; ``python -m talker_rl.captions._heldout`` writes it to
    :data:`HELDOUT_INSTRUCTIONS_FILE`.

    Examples:
        >>> data = build_heldout_instructions()
        >>> data["forms"]["pick"][:2], data["forms"]["onto"][0]
        (['hoist the {object}', 'elevate the {object}'], 'perch the {object} onto the {receptacle}')
    """
    forms = {
        "pick": [f"{verb} the {{object}}" for verb in _VERBS["pick"]],
        "into": [f"{verb} the {{object}} into the {{receptacle}}" for verb in _VERBS["into"]],
        "onto": [f"{verb} the {{object}} onto the {{receptacle}}" for verb in _VERBS["onto"]],
    }
    return {
        "description": "Paraphrased instruction templates held out from training (the diversity study); "
                       "object phrases come from the env instruction, every other word but the function words "
                       "is absent from the env instructions and the caption engine.",
        "builder": "python -m talker_rl.captions._heldout (talker_rl.captions.build_heldout_instructions)",
        "function_words": list(FUNCTION_WORDS),
        "forms": forms,
    }


@lru_cache(maxsize=4)
def _load(path: str) -> dict:
    data = json.loads(Path(path).read_text())
    forms = data.get("forms") if isinstance(data, dict) else None
    if not isinstance(forms, dict) or set(forms) != set(_FORMS) or not all(
        isinstance(t, list) and t and all(isinstance(s, str) for s in t) for t in forms.values()
    ):
        raise ValueError(
            f"{path!r} is not a held-out instruction set (a 'forms' table of {sorted(_FORMS)} -> templates); "
            "rebuild it with `python -m talker_rl.captions._heldout`."
        )
    return data


def load_heldout_instructions(path: str | Path | None = None) -> dict:
    """The stored held-out set (default :data:`HELDOUT_INSTRUCTIONS_FILE`).

    Args:
        path (str | Path, optional): another set file of the same format.

    Raises:
        FileNotFoundError: for a missing file.
        ValueError: for a file that is not such a set.

    Examples:
        >>> load_heldout_instructions() == build_heldout_instructions()
        True
    """
    path = Path(path) if path is not None else HELDOUT_INSTRUCTIONS_FILE
    if not path.is_file():
        raise FileNotFoundError(f"held-out instruction set {str(path)!r} does not exist; build it with "
                                "`python -m talker_rl.captions._heldout`.")
    return _load(str(path))


def instruction_form(instruction: str) -> tuple[str, dict[str, str]]:
    """The form of an env instruction and its object phrases.

    Args:
        instruction (str): the env's instruction (case and spacing are ignored).

    Returns:
        ``(form, {"object": ..., ["receptacle": ...]})``.

    Raises:
        ValueError: for an instruction of no known form (naming the forms).

    Examples:
        >>> instruction_form("put the red can in the bowl")
        ('into', {'object': 'red can', 'receptacle': 'bowl'})
        >>> instruction_form("open the drawer")  # doctest: +IGNORE_EXCEPTION_DETAIL
        Traceback (most recent call last):
        ValueError: no held-out paraphrases for the instruction 'open the drawer' ...
    """
    text = " ".join(str(instruction).lower().split())
    for form, pattern in _FORMS.items():
        match = pattern.match(text)
        if match:
            return form, match.groupdict()
    raise ValueError(
        f"no held-out paraphrases for the instruction {instruction!r}: the set covers the forms "
        f"{ {f: p.pattern for f, p in _FORMS.items()} } (robosuite Lift / Stack / PickPlace, the G1 tabletop tasks, "
        "the point env). Evaluate this task with instructions='env'."
    )


def heldout_instruction(instruction: str, draw: int, *, path: str | Path | None = None) -> str:
    """The held-out paraphrase number ``draw`` (modulo the templates of its form) of an env instruction.

    Args:
        instruction (str): the env's instruction.
        draw (int): which template (taken modulo their number).

    Keyword Args:
        path (str | Path, optional): the set (default: the stored one).

    Raises:
        ValueError: for an instruction of no known form.

    Examples:
        >>> heldout_instruction("pick up the red cube", 0)
        'hoist the red cube'
        >>> heldout_instruction("stack the red cube on the green cube", 1)
        'plonk the red cube onto the green cube'
    """
    form, phrases = instruction_form(instruction)
    templates = load_heldout_instructions(path)["forms"][form]
    return templates[int(draw) % len(templates)].format(**phrases)


class HeldoutInstructions(Transform):
    """Replaces the env's instruction with a seeded draw from the held-out set (evaluation only).

    At reset and at every step, row ``i``'s instruction becomes
    :func:`heldout_instruction` of the env's instruction with draw
    ``mix_seed(seed, episode seed, instruction)``, so an episode keeps one
    paraphrase, each episode seed picks its own, and ``env.set_seed``
    determines it. Place it after :class:`~talker_rl.transforms.EpisodeSeed`
    and before :class:`~talker_rl.transforms.InstructionParser`.

    Keyword Args:
        seed (int): mixed into the draw. Default 0.
        path (str | Path, optional): the set (default: the stored one).
        instruction_key (NestedKey): Default ``schema.INSTRUCTION_KEY``.
        episode_seed_key (NestedKey): Default ``schema.EPISODE_SEED_KEY``.

    Raises:
        KeyError: when the instruction or the episode seed is missing.
        ValueError: for an instruction of no known form.

    Examples:
        >>> from torchrl.envs import Compose, TransformedEnv
        >>> from talker_rl.testing import PointTabletopEnv
        >>> from talker_rl.transforms import EpisodeSeed, InstructionParser
        >>> env = TransformedEnv(PointTabletopEnv(image_size=32), Compose(
        ...     EpisodeSeed(), HeldoutInstructions(), InstructionParser(max_objects=2)))
        >>> _ = env.set_seed(0)
        >>> td = env.rollout(3)
        >>> print(sorted(set(td["language_instruction"])), td.get("object_queries")[0].tolist())
        ['elevate the red cube'] ['red cube', '']
    """

    def __init__(
        self,
        *,
        seed: int = 0,
        path: str | Path | None = None,
        instruction_key: NestedKey = schema.INSTRUCTION_KEY,
        episode_seed_key: NestedKey = schema.EPISODE_SEED_KEY,
    ) -> None:
        super().__init__(in_keys=[instruction_key, episode_seed_key], out_keys=[instruction_key])
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise TypeError(f"seed must be an int, got {type(seed).__name__}: {seed!r}.")
        self.seed = seed
        self.path = None if path is None else str(path)
        load_heldout_instructions(self.path)  # a missing or broken set fails here
        self.instruction_key = instruction_key
        self.episode_seed_key = episode_seed_key

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        from talker_rl.transforms._base import _flat_strings, _require, _string_stack, mix_seed

        batch = next_tensordict.batch_size
        texts = [str(t) for t in _flat_strings(_require(self, next_tensordict, self.instruction_key,
                                                        "instruction_key"), batch)]
        seeds = _require(self, next_tensordict, self.episode_seed_key, "episode_seed_key").reshape(-1).tolist()
        rows = [heldout_instruction(text, mix_seed(self.seed, int(s), text), path=self.path)
                for text, s in zip(texts, seeds)]
        next_tensordict.set(self.instruction_key, _string_stack(rows, batch))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)


def _main() -> None:
    HELDOUT_INSTRUCTIONS_FILE.parent.mkdir(parents=True, exist_ok=True)
    HELDOUT_INSTRUCTIONS_FILE.write_text(json.dumps(build_heldout_instructions(), indent=1) + "\n")


if __name__ == "__main__":
    _main()
