"""A word-level tokenizer built in the repository: no downloaded vocabulary or weights.

    tok = Tokenizer.for_suite("libero_object")       # LIBERO's instructions + every recovery directive
    ids = tok.encode("pick up the ketchup and place it in the basket", max_len=64)   # (64,) int32
    ids = tok.encode_batch(prompts, max_len=64)      # (B, 64) int32
    tok = Tokenizer.from_dict(tok.as_dict())          # stored inside a policy checkpoint

Text is lower-cased and split by `WORD` into runs of letters and digits and single punctuation
marks ("place it there." -> "place", "it", "there", "."). Ids: 0 pads, 1 is any word outside the
vocabulary, then the vocabulary's words in sorted order, so the same texts always give the same ids.
A suite's vocabulary (`for_suite`) holds its LIBERO instructions (`libero_data.task_order` +
`task_language`, what openpi sends as the prompt), the words of its BDDL files' object, fixture
and region names (what a recovery record's context fills into a directive), and the words of
`corrector.prompts.MARKER` and every directive template: so a recovery prompt
`q + " Immediate recovery: " + directive` tokenizes without unknown words.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence

import numpy as np

PAD, UNK = 0, 1
SPECIAL = ("<pad>", "<unk>")  # ids 0 and 1
WORD = re.compile(r"[a-z0-9]+|[^\sa-z0-9]")  # a run of letters / digits, or one punctuation mark
_NAME_INDEX = re.compile(r"_\d+$")  # BDDL instance suffix: "alphabet_soup_1" -> "alphabet_soup"


def words(text: str) -> list[str]:
    """ "Put it there." -> ["put", "it", "there", "."]."""
    return WORD.findall(text.lower())


class Tokenizer:
    """Words -> ids over a fixed vocabulary (see the module docstring)."""

    def __init__(self, vocab: Sequence[str]):
        vocab = list(vocab)
        if len(set(vocab)) != len(vocab):
            raise ValueError("tokenizer vocabulary has repeated words")
        bad = [w for w in vocab if w in SPECIAL or words(w) != [w]]
        if bad:
            raise ValueError(f"tokenizer vocabulary holds entries that are not single lower-case tokens: {bad[:5]}")
        self.vocab = vocab
        self._ids = {w: i + len(SPECIAL) for i, w in enumerate(vocab)}

    @classmethod
    def from_texts(cls, texts: Iterable[str]) -> Tokenizer:
        """The sorted set of `words` of `texts`."""
        return cls(sorted({w for t in texts for w in words(t)}))

    @classmethod
    def for_suite(cls, suite: str) -> Tokenizer:
        """Every word a prompt of `suite` can hold: instructions, directives, scene names."""
        from corrector import prompts
        from envs_mjx import bddl, libero_data

        texts = [prompts.MARKER, *prompts.DIRECTIVES.values()]
        for task in libero_data.task_order(suite):
            texts.append(libero_data.task_language(task))
            spec = bddl.load_task(suite, task)
            for name in (*spec.objects, *spec.fixtures, *spec.regions):
                texts.append(_NAME_INDEX.sub("", name).replace("_", " "))
        # Template slots ("{object}") are not words of any prompt.
        return cls.from_texts(re.sub(r"\{\w+\}", " ", t) for t in texts)

    def __len__(self) -> int:
        """Ids in use: the vocabulary plus pad and unk (the embedding table's rows)."""
        return len(self.vocab) + len(SPECIAL)

    def ids(self, text: str) -> list[int]:
        """Unpadded ids of `text`; unknown words -> UNK."""
        return [self._ids.get(w, UNK) for w in words(text)]

    def encode(self, text: str, max_len: int) -> np.ndarray:
        """-> (max_len,) int32, zero-padded. Raises ValueError if `text` has more than `max_len` tokens
        (a cut prompt would silently lose its recovery directive)."""
        ids = self.ids(text)
        if len(ids) > max_len:
            raise ValueError(
                f"prompt has {len(ids)} tokens; this tokenizer encodes at most {max_len} "
                f"(prompt: {text[:80]!r}{'...' if len(text) > 80 else ''})"
            )
        out = np.zeros(max_len, np.int32)
        out[: len(ids)] = ids
        return out

    def encode_batch(self, texts: Sequence[str], max_len: int) -> np.ndarray:
        """-> (B, max_len) int32."""
        return np.stack([self.encode(t, max_len) for t in texts]) if len(texts) else np.zeros((0, max_len), np.int32)

    def decode(self, ids: Iterable[int]) -> str:
        """Ids -> words joined by spaces (pads dropped, unknown words as <unk>)."""
        table = [*SPECIAL, *self.vocab]
        return " ".join(table[i] for i in ids if i != PAD)

    def unknown(self, text: str) -> list[str]:
        """The words of `text` outside the vocabulary."""
        return [w for w in words(text) if w not in self._ids]

    def as_dict(self) -> dict:
        return {"kind": "word", "special": list(SPECIAL), "vocab": list(self.vocab)}

    @classmethod
    def from_dict(cls, d: dict) -> Tokenizer:
        if not isinstance(d, dict) or d.get("kind") != "word" or d.get("special") != list(SPECIAL):
            raise ValueError(
                f"not a word-level tokenizer record (expected kind 'word' and special {list(SPECIAL)}); "
                f"got keys {sorted(d) if isinstance(d, dict) else type(d).__name__}"
            )
        return cls(d["vocab"])
