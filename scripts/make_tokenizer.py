"""Regenerate the tokenizer shipped with talker_rl (talker_rl/modules/assets/tokenizer.json).

Usage: python scripts/make_tokenizer.py [--out PATH] [--vocab-size 1024]

Trains a byte-level BPE with `tokenizers` on the generated corpus of
instructions and <spatial> captions of talker_rl.modules._tokenizer. The result
is deterministic (same corpus, same trainer settings, same file). After a
regeneration that changes the file, regenerate the policy regression artifact:
python tests/modules/test_regression.py --regenerate
"""
from __future__ import annotations

import argparse

from talker_rl.modules._tokenizer import DEFAULT_TOKENIZER_PATH, save_default_tokenizer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default=str(DEFAULT_TOKENIZER_PATH))
    parser.add_argument("--vocab-size", type=int, default=1024)
    args = parser.parse_args()
    path = save_default_tokenizer(args.out, vocab_size=args.vocab_size)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
