"""The paraphrase tables meet the paper's counts and have one meaning per phrase."""
from __future__ import annotations

import pytest

from talker_rl.captions import Lexicon, normalise_phrase
from talker_rl.captions._lexicon import CATEGORY_SYNONYMS, RELATION_PHRASES, RELATIONS


def test_six_to_ten_synonyms_per_relation():
    assert set(RELATION_PHRASES) == set(RELATIONS) == {"left", "right", "above", "below", "nearer", "farther"}
    for relation, phrases in RELATION_PHRASES.items():
        assert 6 <= len(set(map(normalise_phrase, phrases))) <= 10, relation


def test_three_to_five_synonyms_per_category():
    assert len(CATEGORY_SYNONYMS) >= 30
    for category, synonyms in CATEGORY_SYNONYMS.items():
        assert 3 <= len(set(synonyms)) <= 5, category
        assert synonyms[0] == category


def test_no_phrase_has_two_meanings():
    seen = {}
    for relation, phrase, _ in Lexicon().all_relation_phrases():
        key = normalise_phrase(phrase)
        assert seen.setdefault(key, relation) == relation, phrase


def test_extend_and_category_lookup():
    lexicon = Lexicon()
    assert lexicon.extend("below", "south of")
    assert not lexicon.extend("below", "South  of")
    assert lexicon.extend("left", "on my port side") and "on my port side" in lexicon.egocentric["left"]
    assert "south of" not in Lexicon().relations["below"]  # copies are independent
    assert lexicon.category_synonyms("cream cheese")[0] == "cheese"
    assert lexicon.category_synonyms("zorb") == ["zorb"]
    with pytest.raises(ValueError, match=r"Unknown relation 'under'. Available: \['above'"):
        lexicon.extend("under", "x")
    with pytest.raises(ValueError, match="non-empty"):
        lexicon.extend("left", "  ")
