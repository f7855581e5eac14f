"""The offline text tokenizer of :class:`~talker_rl.modules.InContextVLA`.

Nothing can be downloaded, so the default policy ships its own tokenizer: a
byte-level BPE (any string is encodable, nothing maps to ``<unk>``) trained with
`tokenizers <https://huggingface.co/docs/tokenizers>`_ on a generated corpus of
manipulation instructions and ``<spatial>...</spatial>`` captions (coordinates,
depths, offsets, directional phrases), saved as
``talker_rl/modules/assets/tokenizer.json`` and loaded as a
:class:`transformers.PreTrainedTokenizerFast`.

Regenerate the shipped file (deterministic: the same corpus and trainer
settings give the same file) with::

    python scripts/make_tokenizer.py            # or:
    python -c "from talker_rl.modules import save_default_tokenizer; save_default_tokenizer()"

After a regeneration the vocabulary may change: regenerate the regression
artifact of the policy too (see ``tests/modules/test_regression.py``).

Special tokens (single ids, never split): ``<pad> <bos> <eos> <unk>`` and the
prompt placeholders ``<sep>`` (the separator before the actions),
``<image>``, ``<state>``, ``<action>``; the evidence tags ``<spatial>`` and
``</spatial>`` are single ordinary tokens (kept by ``decode``).
"""
from __future__ import annotations

import random
from pathlib import Path

__all__ = [
    "SPECIAL_TOKENS",
    "EVIDENCE_OPEN",
    "EVIDENCE_CLOSE",
    "DEFAULT_TOKENIZER_PATH",
    "tokenizer_corpus",
    "train_tokenizer",
    "load_default_tokenizer",
    "save_default_tokenizer",
    "ensure_prompt_tokens",
]

#: Placeholders and control tokens, by role.
SPECIAL_TOKENS: dict[str, str] = {
    "pad": "<pad>",
    "bos": "<bos>",
    "eos": "<eos>",
    "unk": "<unk>",
    "sep": "<sep>",
    "image": "<image>",
    "state": "<state>",
    "action": "<action>",
}
EVIDENCE_OPEN = "<spatial>"
EVIDENCE_CLOSE = "</spatial>"
#: The tokenizer shipped with the package.
DEFAULT_TOKENIZER_PATH = Path(__file__).parent / "assets" / "tokenizer.json"

_DEFAULT_VOCAB_SIZE = 1024
_DEFAULT_CORPUS_SIZE = 6000
_DEFAULT_SEED = 0

_COLOURS = "red green blue white black yellow orange purple pink brown grey silver".split()
_OBJECTS = (
    "cube mug plate bowl can box block drawer door cup bottle basket ketchup bread milk "
    "cheese butter pot pan kettle book lid cabinet microwave stove faucet peg nut"
).split()
_SIZES = ["", "small ", "large ", "tall ", "open "]
_PLACES = (
    "left plate|right plate|top drawer|bottom drawer|basket|tray|shelf|stove|sink|table|box|"
    "cabinet|wooden cabinet|red bowl|black bowl|plate"
).split("|")
_VERBS_OBJECT = [
    "pick up the {o}", "lift the {o}", "grasp the {o}", "grab the {o}", "reach the {o}",
    "push the {o}", "open the {o}", "close the {o}", "turn on the {o}", "slide the {o}",
]
_VERBS_PLACE = [
    "put the {o} on the {p}", "place the {o} in the {p}", "move the {o} to the {p}",
    "stack the {o} on the {p}", "put the {o} into the {p}", "pick up the {o} and place it on the {p}",
]
_HORIZONTAL = ["left", "right", "to the left of", "to the right of", "left of", "right of"]
_VERTICAL = ["above", "below", "higher than", "lower than", "over", "under"]
_DEPTH_WORDS = [
    "nearer", "farther", "closer to the camera", "farther away", "at about the same depth",
    "slightly farther", "slightly nearer", "much farther", "much nearer",
]
_REGIONS = [
    "upper-left", "upper-center", "upper-right", "center-left", "center", "center-right",
    "lower-left", "lower-center", "lower-right",
]


def _object_phrase(rng: random.Random) -> str:
    return f"{rng.choice(_SIZES)}{rng.choice(_COLOURS)} {rng.choice(_OBJECTS)}".strip()


def _instruction(rng: random.Random) -> str:
    obj = _object_phrase(rng)
    if rng.random() < 0.5:
        return rng.choice(_VERBS_OBJECT).format(o=obj)
    return rng.choice(_VERBS_PLACE).format(o=obj, p=rng.choice(_PLACES))


def _caption(rng: random.Random) -> str:
    """One ``<spatial>`` caption in one of several phrasings (coordinates, regions, relations)."""
    state = rng.choice(["open", "closed"])
    gu, gv, gd = rng.randint(0, 255), rng.randint(0, 255), rng.random()
    parts = []
    style = rng.randrange(4)
    if style == 0:
        parts.append(f"The gripper is at ({gu},{gv}), depth {gd:.2f}.")
    elif style == 1:
        parts.append(f"My {state} gripper sits {rng.choice(_REGIONS)}.")
    elif style == 2:
        parts.append(f"gripper: (x={gu}, y={gv}, depth={gd:.2f}, {state});")
    else:
        parts.append(f"The {state} gripper is near pixel {gu}, {gv} at relative depth {gd:.2f}.")
    for _ in range(rng.randint(1, 2)):
        name = _object_phrase(rng)
        ou, ov, od = rng.randint(0, 255), rng.randint(0, 255), rng.random()
        du, dv, dd = ou - gu, ov - gv, od - gd
        if style == 0:
            parts.append(
                f"The {name} is at ({ou},{ov}), depth {od:.2f}. The {name.split()[-1]} is "
                f"{abs(du)} px {'right' if du >= 0 else 'left'} and {abs(dv)} px "
                f"{'below' if dv >= 0 else 'above'} the gripper, with {dd:+.2f} depth difference "
                f"indicating that it is {'farther away' if dd < 0 else 'nearer'}."
            )
        elif style == 1:
            parts.append(
                f"The {name} lies {rng.choice(_REGIONS)}, {rng.choice(_DEPTH_WORDS)} on the table, "
                f"and {rng.choice(_VERTICAL)} the gripper's current height."
            )
        elif style == 2:
            parts.append(f"{name}: (x={ou}, y={ov}, depth={od:.2f});")
        else:
            parts.append(
                f"The {name} is {rng.choice(_HORIZONTAL)} and {rng.choice(_VERTICAL)} the gripper, "
                f"{rng.choice(_DEPTH_WORDS)}; offset ({du:+d}, {dv:+d}) px."
            )
    if rng.random() < 0.2:
        parts.append("The target object was not found; it may be occluded.")
    return EVIDENCE_OPEN + " ".join(parts) + EVIDENCE_CLOSE


def tokenizer_corpus(*, size: int = _DEFAULT_CORPUS_SIZE, seed: int = _DEFAULT_SEED) -> list[str]:
    """The generated training corpus: alternating instructions and captions.

    Keyword Args:
        size (int): number of lines. Defaults to 6000.
        seed (int): seed of the generator. Defaults to 0.

    Raises:
        ValueError: when ``size < 1``.

    Examples:
        >>> corpus = tokenizer_corpus(size=4, seed=0)
        >>> len(corpus), corpus[1].startswith("<spatial>")
        (4, True)
    """
    if size < 1:
        raise ValueError(f"size must be >= 1, got {size}.")
    rng = random.Random(seed)
    return [_instruction(rng) if i % 2 == 0 else _caption(rng) for i in range(size)]


def train_tokenizer(corpus: list[str] | None = None, *, vocab_size: int = _DEFAULT_VOCAB_SIZE):
    """Train a byte-level BPE on ``corpus`` and wrap it as a ``PreTrainedTokenizerFast``.

    Args:
        corpus (list of str, optional): training text; defaults to
            :func:`tokenizer_corpus`.

    Keyword Args:
        vocab_size (int): target size of the BPE vocabulary (the special and
            tag tokens included). Defaults to 1024.

    Returns:
        A :class:`transformers.PreTrainedTokenizerFast` with the prompt tokens
        of :func:`ensure_prompt_tokens`.

    Raises:
        ValueError: when ``vocab_size`` cannot hold the byte alphabet and the
            special tokens (< 300).

    Examples:
        >>> tok = train_tokenizer(tokenizer_corpus(size=200), vocab_size=320)
        >>> tok.convert_ids_to_tokens(tok("<spatial>").input_ids)
        ['<spatial>']
    """
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    if vocab_size < 300:
        raise ValueError(
            f"vocab_size must be >= 300 (256 bytes + special tokens), got {vocab_size}."
        )
    corpus = tokenizer_corpus() if corpus is None else list(corpus)
    tokenizer = Tokenizer(models.BPE(unk_token=SPECIAL_TOKENS["unk"]))
    tokenizer.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tokenizer.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=list(SPECIAL_TOKENS.values()),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    # The tags are not learned from the corpus: strip them so that merges are
    # spent on the caption text, and add them as single tokens afterwards.
    text = [line.replace(EVIDENCE_OPEN, "").replace(EVIDENCE_CLOSE, "") for line in corpus]
    tokenizer.train_from_iterator(text, trainer=trainer)
    return _wrap(tokenizer)


def _wrap(tokenizer):
    from transformers import PreTrainedTokenizerFast

    wrapped = PreTrainedTokenizerFast(tokenizer_object=tokenizer)
    return ensure_prompt_tokens(wrapped)


def ensure_prompt_tokens(tokenizer):
    """Add the prompt tokens to a Hugging Face tokenizer where missing (in place).

    Use it on the tokenizer of a pretrained backbone, then resize the model's
    embeddings to ``len(tokenizer)`` (:class:`~talker_rl.modules.InContextVLA`
    does both).

    Args:
        tokenizer: a ``transformers`` fast tokenizer.

    Returns:
        The same tokenizer, with ``<pad> <bos> <eos> <unk> <sep> <image> <state>
        <action>`` registered as special tokens and ``<spatial>``/``</spatial>``
        as ordinary single tokens. Existing pad/bos/eos tokens are kept.

    Examples:
        >>> tok = ensure_prompt_tokens(load_default_tokenizer())
        >>> tok.convert_tokens_to_ids("<sep>") != tok.unk_token_id
        True
    """
    from tokenizers import AddedToken

    extra = {}
    for role in ("pad", "bos", "eos", "unk"):
        if getattr(tokenizer, f"{role}_token", None) is None:
            extra[f"{role}_token"] = SPECIAL_TOKENS[role]
    placeholders = [SPECIAL_TOKENS[r] for r in ("sep", "image", "state", "action")]
    vocab = tokenizer.get_vocab()
    missing = [t for t in placeholders if t not in vocab]
    if extra:
        tokenizer.add_special_tokens(extra)
    if missing:
        tokenizer.add_tokens([AddedToken(t, special=True, normalized=False) for t in missing], special_tokens=True)
    tags = [t for t in (EVIDENCE_OPEN, EVIDENCE_CLOSE) if t not in tokenizer.get_vocab()]
    if tags:
        tokenizer.add_tokens([AddedToken(t, special=False, normalized=False) for t in tags])
    return tokenizer


def load_default_tokenizer(path: str | Path | None = None):
    """Load the tokenizer shipped with the package (offline).

    Args:
        path (str or Path, optional): another ``tokenizer.json``; defaults to
            :data:`DEFAULT_TOKENIZER_PATH`.

    Raises:
        FileNotFoundError: when the file is missing (regenerate it with
            ``python scripts/make_tokenizer.py``).

    Examples:
        >>> tok = load_default_tokenizer()
        >>> tok.decode(tok("<spatial>gripper at (3,4)</spatial>").input_ids)
        '<spatial>gripper at (3,4)</spatial>'
    """
    from tokenizers import Tokenizer

    path = DEFAULT_TOKENIZER_PATH if path is None else Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"tokenizer file {str(path)!r} does not exist. Regenerate the default one with "
            "`python scripts/make_tokenizer.py` (or talker_rl.modules.save_default_tokenizer())."
        )
    return _wrap(Tokenizer.from_file(str(path)))


def save_default_tokenizer(path: str | Path | None = None, *, vocab_size: int = _DEFAULT_VOCAB_SIZE) -> Path:
    """Train the default tokenizer and write its ``tokenizer.json``.

    Args:
        path (str or Path, optional): where to write; defaults to
            :data:`DEFAULT_TOKENIZER_PATH` (the file shipped with the package).

    Keyword Args:
        vocab_size (int): BPE vocabulary size. Defaults to 1024.

    Returns:
        The path written.

    Examples:
        >>> import tempfile, os
        >>> out = save_default_tokenizer(os.path.join(tempfile.mkdtemp(), "tok.json"))  # doctest: +SKIP
    """
    path = DEFAULT_TOKENIZER_PATH if path is None else Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tokenizer = train_tokenizer(vocab_size=vocab_size)
    tokenizer.backend_tokenizer.save(str(path))
    return path
