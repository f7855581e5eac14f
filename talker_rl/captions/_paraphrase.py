"""Offline paraphrase expansion with a causal LM, gated by the round-trip filter.

The paper's paraphrase tables are "hand-curated and then expanded with an
offline LLM pass that is itself round-trip filtered". :class:`ParaphraseExpander`
does both halves with any transformers causal LM (or any text generator):

* :meth:`ParaphraseExpander.propose_realizations` prompts the model with the
  paper's renderer prompt (:data:`RENDERER_PROMPT`, appendix L (ii)) for an
  evidence tuple and keeps only the generated realisations that pass the
  round-trip filter against that tuple;
* :meth:`ParaphraseExpander.expand_lexicon` asks for new wordings of the
  relation phrases and adds a candidate to the lexicon only if it passes
  :meth:`ParaphraseExpander.vet_phrase`: on probe tuples where only that
  relation holds, a caption using the phrase must round-trip to exactly that
  relation, read with the current tables it must not already state something
  else (a flipped relation, a negation, a number), and on the opposite probe
  it must be rejected.

Every candidate is counted; :class:`ExpansionReport` gives the rejection rate.
transformers is imported only when a model is loaded from a path.
"""
from __future__ import annotations

import random
import re
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from talker_rl import schema
from talker_rl.captions import _lexicon as lx
from talker_rl.captions._lexicon import Lexicon, normalise_phrase
from talker_rl.captions._parser import CLOSE_TAG, OPEN_TAG, RoundTripFilter, _parse, entity_table
from talker_rl.captions._tuple import EvidenceTuple, GripperEvidence, ObjectEvidence

__all__ = ["RENDERER_PROMPT", "ParaphraseExpander", "ExpansionReport"]

#: The offline paraphrase renderer prompt of the paper (appendix L, listing (ii)).
RENDERER_PROMPT: dict[str, str] = {
    "system": (
        "You rewrite a robot's spatial evidence into natural language for training data. You must "
        "preserve the exact geometric meaning and must not introduce facts not present in the input tuple."
    ),
    "user": (
        "Evidence: gripper=({u_g}, {v_g}, {d_g}), object=({u_o}, {v_o}, {d_o}), pixel_offset=({dx}, {dy}), "
        "depth_diff={dd}, source={source}. Produce ONE realization that: (a) uses {style} reference style, "
        "(b) is coordinate-rich only if source=detector, (c) verbalizes depth_diff as {depth_style}, "
        "(d) wraps the result in <spatial>...</spatial> tags."
    ),
}

_PHRASE_REQUEST = (
    'Give another phrase with exactly the meaning of "{phrase}" (the object is {meaning} the gripper in '
    'the image). Answer with the phrase only.\nPhrase: "'
)
_MEANING = {
    "left": "to the left of",
    "right": "to the right of",
    "above": "higher than",
    "below": "lower than",
    "nearer": "nearer to the camera than",
    "farther": "farther from the camera than",
}


@dataclass
class ExpansionReport:
    """Outcome of an expansion pass.

    Attributes:
        proposed: candidates generated.
        accepted: candidates that passed the round-trip filter (and were new).
        rejected: candidates rejected; ``reasons`` counts why.
        entries: the accepted entries (phrases as ``(relation, phrase)``, or realisations).
    """

    proposed: int = 0
    accepted: int = 0
    rejected: int = 0
    duplicates: int = 0
    reasons: Counter = field(default_factory=Counter)
    entries: list = field(default_factory=list)

    @property
    def rejection_rate(self) -> float:
        """Rejected / proposed (duplicates of known entries count as neither)."""
        judged = self.proposed - self.duplicates
        return self.rejected / judged if judged else 0.0


def _load(model: Any, tokenizer: Any):
    if isinstance(model, str):
        from transformers import AutoModelForCausalLM, AutoTokenizer

        tokenizer = tokenizer or AutoTokenizer.from_pretrained(model)
        model = AutoModelForCausalLM.from_pretrained(model)
    if tokenizer is None:
        raise ValueError(
            "ParaphraseExpander needs the model's tokenizer: pass tokenizer=..., a model path "
            "(str) to load both, or generator=callable(prompt, n) -> list[str]."
        )
    return model, tokenizer


class ParaphraseExpander:
    """Grows the paraphrase tables with a causal LM; only round-trip-verified entries are kept.

    Args:
        model: a transformers causal LM (``PreTrainedModel``), or a local dir /
            model id loaded with ``AutoModelForCausalLM`` (requires transformers).
            Ignored when ``generator`` is given.
        tokenizer: its tokenizer (loaded with the model when ``model`` is a str).

    Keyword Args:
        generator (Callable[[str, int], list[str]] | None): any text generator
            ``(prompt, n) -> n continuations``, instead of a model.
        lexicon (Lexicon | None): the tables to extend. Default: a private copy
            of the built-in tables (``Lexicon()``).
        max_new_tokens (int): generation length. Default 48.
        temperature (float): sampling temperature. Default 1.0.
        seed (int): seed of the sampling and of the probe tuples. Default 0.
        filter_kwargs: tolerances for :class:`RoundTripFilter`.

    Raises:
        ValueError: when neither a model with its tokenizer nor a generator is given.

    Examples:
        >>> from talker_rl.captions import ParaphraseExpander
        >>> fake = lambda prompt, n: ["leftwards of", "to the right of", "not left of"][:n]
        >>> expander = ParaphraseExpander(generator=fake)
        >>> report = expander.expand_lexicon(["left"], per_relation=3)
        >>> report.entries, report.rejected, round(report.rejection_rate, 2)
        ([('left', 'leftwards of')], 2, 0.67)
    """

    def __init__(
        self,
        model: Any = None,
        tokenizer: Any = None,
        *,
        generator: Callable[[str, int], list[str]] | None = None,
        lexicon: Lexicon | None = None,
        max_new_tokens: int = 48,
        temperature: float = 1.0,
        seed: int = 0,
        **filter_kwargs: float,
    ) -> None:
        if generator is None:
            if model is None:
                raise ValueError(
                    "ParaphraseExpander needs model= (with tokenizer=) or generator=callable(prompt, n)."
                )
            self.model, self.tokenizer = _load(model, tokenizer)
        else:
            self.model, self.tokenizer = None, None
        self.generator = generator
        self.lexicon = lexicon or Lexicon()
        self.max_new_tokens = int(max_new_tokens)
        self.temperature = float(temperature)
        self.seed = int(seed)
        self.filter_kwargs = dict(filter_kwargs)
        self.filter = RoundTripFilter(lexicon=self.lexicon, **filter_kwargs)

    # -- generation ---------------------------------------------------------------
    def generate(self, prompt: str, n: int) -> list[str]:
        """``n`` sampled continuations of ``prompt`` (the new text only)."""
        if self.generator is not None:
            return [str(x) for x in self.generator(prompt, n)][:n]
        import torch

        torch.manual_seed(self.seed)
        inputs = self.tokenizer(prompt, return_tensors="pt")
        pad = self.tokenizer.pad_token_id
        if pad is None:
            pad = self.tokenizer.eos_token_id if self.tokenizer.eos_token_id is not None else 0
        with torch.no_grad():
            output = self.model.generate(
                **inputs,
                do_sample=True,
                temperature=self.temperature,
                max_new_tokens=self.max_new_tokens,
                num_return_sequences=int(n),
                pad_token_id=pad,
            )
        new = output[:, inputs["input_ids"].shape[-1] :]
        return self.tokenizer.batch_decode(new, skip_special_tokens=True)

    def prompt(self, t: EvidenceTuple, *, style: str = "relative-offset", depth_style: str = "actionable hint") -> str:
        """The renderer prompt (system + user) for the gripper and the target of ``t``.

        Raises:
            ValueError: when ``t`` has no visible gripper or no located target.
        """
        g = next((g for g in t.grippers if g.uv is not None), None)
        o = t.objects[0] if t.objects else None
        if g is None or o is None or o.uv is None:
            raise ValueError("prompt needs a tuple with a visible gripper and a located first object.")

        def fmt(x: float | None) -> str:
            return "unknown" if x is None else f"{x:.2f}"

        dd = None if (o.depth is None or g.depth is None) else o.depth - g.depth
        user = RENDERER_PROMPT["user"].format(
            u_g=round(g.uv[0]), v_g=round(g.uv[1]), d_g=fmt(g.depth),
            u_o=round(o.uv[0]), v_o=round(o.uv[1]), d_o=fmt(o.depth),
            dx=round(o.uv[0] - g.uv[0]), dy=round(o.uv[1] - g.uv[1]),
            dd="unknown" if dd is None else f"{dd:+.2f}",
            source="detector" if o.source == schema.SOURCE_DETECTOR else "vlm_fallback",
            style=style, depth_style=depth_style,
        )
        return f"SYSTEM: {RENDERER_PROMPT['system']}\nUSER: {user}\nASSISTANT: {OPEN_TAG}"

    # -- realisations -----------------------------------------------------------------
    def propose_realizations(self, t: EvidenceTuple, n: int = 4, **prompt_kwargs: str) -> ExpansionReport:
        """Generate ``n`` realisations of ``t`` and keep those that pass the round-trip filter."""
        report = ExpansionReport()
        for text in self.generate(self.prompt(t, **prompt_kwargs), n):
            report.proposed += 1
            body = text.split(CLOSE_TAG)[0].strip()
            candidate = f"{OPEN_TAG}{body}{CLOSE_TAG}"
            result = self.filter.check(t, candidate)
            if result.ok:
                report.accepted += 1
                report.entries.append(candidate)
            else:
                report.rejected += 1
                for reason in result.reasons:
                    report.reasons[reason.split(" ", 1)[0]] += 1
        return report

    # -- lexicon ------------------------------------------------------------------------
    @staticmethod
    def clean_phrase(text: str) -> str:
        """The candidate phrase in a generation: up to the closing quote or line end, letters only."""
        text = text.split('"')[0].split("\n")[0]
        text = re.sub(r"</?spatial>", " ", text)
        return " ".join(text.strip().strip(".;,").split()[:8])

    def _probes(self, relation: str) -> tuple[list[EvidenceTuple], list[EvidenceTuple]]:
        """Tuples where only ``relation`` holds, and where only its inverse holds."""
        axis, sign = lx.RELATIONS[relation]
        rng = random.Random(self.seed)
        holds, opposite = [], []
        for _ in range(3):
            g_uv = (rng.uniform(60, 100), rng.uniform(60, 100))
            g_depth = rng.uniform(0.4, 0.6)
            for s, bucket in ((sign, holds), (-sign, opposite)):
                du = s * rng.uniform(20, 40) if axis == "u" else 0.0
                dv = s * rng.uniform(20, 40) if axis == "v" else 0.0
                dd = s * rng.uniform(0.15, 0.3) if axis == "d" else 0.0
                bucket.append(
                    EvidenceTuple.build(
                        grippers=[GripperEvidence(g_uv, depth=g_depth, open=True)],
                        objects=[ObjectEvidence("mug", (g_uv[0] + du, g_uv[1] + dv), depth=g_depth + dd)],
                        image_size=160,
                    )
                )
        return holds, opposite

    def vet_phrase(self, relation: str, phrase: str) -> tuple[bool, str]:
        """Whether ``phrase`` may join the table of ``relation`` (and why not).

        Returns:
            ``(True, "ok")``, ``(False, "duplicate")`` for a known phrase, or
            ``(False, reason)``.

        Raises:
            ValueError: for an unknown relation.
        """
        if relation not in lx.RELATIONS:
            raise ValueError(f"Unknown relation {relation!r}. Available: {sorted(lx.RELATIONS)}.")
        phrase = self.clean_phrase(phrase)
        words = normalise_phrase(phrase).split()
        if not words or not all(re.fullmatch(r"[a-z']+", w) for w in words):
            return False, "malformed"
        if any(normalise_phrase(p) == " ".join(words) for _, p, _ in self.lexicon.all_relation_phrases() if _ == relation):
            return False, "duplicate"
        ego = "my" in words or "me" in words
        sentence = f"{OPEN_TAG}The mug is {phrase}{'' if ego else ' the gripper'}.{CLOSE_TAG}"
        holds, opposite = self._probes(relation)
        table = entity_table(["mug"])
        # 1. read with the current tables, the phrase must state nothing else already
        axis, sign = lx.RELATIONS[relation]
        expected = ("depth_order" if axis == "d" else "direction", axis, sign)
        current = _parse(sentence, table, self.lexicon)
        if current.errors:
            return False, "unparseable"
        if current.claims:
            known = [(c.kind, c.axis, c.sign) for c in current.claims] == [expected]
            if known and all(self.filter.check(t, sentence).ok for t in holds):
                return False, "duplicate"
            return False, "contradiction"
        # 2. with the phrase added, it must round-trip to exactly this relation
        trial = Lexicon(base=self.lexicon)
        trial.extend(relation, phrase)
        trial_filter = RoundTripFilter(lexicon=trial, **self.filter_kwargs)
        parsed = _parse(sentence, entity_table(["mug"], lexicon=trial), trial)
        kinds = [(c.kind, c.axis, c.sign) for c in parsed.claims]
        if not parsed.ok or kinds != [expected]:
            return False, "roundtrip"
        if not all(trial_filter.check(t, sentence).ok for t in holds):
            return False, "roundtrip"
        if any(trial_filter.check(t, sentence).ok for t in opposite):
            return False, "roundtrip"
        return True, "ok"

    def expand_lexicon(self, relations: Sequence[str] | None = None, *, per_relation: int = 8) -> ExpansionReport:
        """Propose ``per_relation`` new phrases per relation; add those that pass :meth:`vet_phrase`.

        The lexicon is extended in place (its ``version`` changes, so parsers
        and engines sharing it rebuild their matchers).
        """
        report = ExpansionReport()
        for relation in relations or list(lx.RELATIONS):
            if relation not in lx.RELATIONS:
                raise ValueError(f"Unknown relation {relation!r}. Available: {sorted(lx.RELATIONS)}.")
            seed_phrase = self.lexicon.relations[relation][0]
            prompt = (
                f"SYSTEM: {RENDERER_PROMPT['system']}\nUSER: "
                + _PHRASE_REQUEST.format(phrase=seed_phrase, meaning=_MEANING[relation])
            )
            for text in self.generate(prompt, per_relation):
                report.proposed += 1
                ok, reason = self.vet_phrase(relation, text)
                if ok:
                    phrase = self.clean_phrase(text)
                    self.lexicon.extend(relation, phrase)
                    report.accepted += 1
                    report.entries.append((relation, phrase))
                elif reason == "duplicate":
                    report.duplicates += 1
                else:
                    report.rejected += 1
                    report.reasons[reason] += 1
        return report

