"""Word-level tokenizer for task instructions (the compact stand-in for the VLM's tokenizer).

The vocabulary is stored in the checkpoint, so a policy always decodes with the words it was
trained on; unknown words map to <unk> rather than failing at deployment time.
"""
from __future__ import annotations

import re
from collections.abc import Iterable

import torch

SPECIALS = ["<pad>", "<unk>", "<bos>", "<eos>"]
PAD, UNK, BOS, EOS = range(4)


def words(text: str) -> list[str]:
    return re.findall(r"[a-z0-9]+|[^\sa-z0-9]", text.lower())


class Tokenizer:
    def __init__(self, vocab: list[str], max_len: int = 16):
        if vocab[: len(SPECIALS)] != SPECIALS:
            raise ValueError(f"vocab must start with {SPECIALS}, got {vocab[:len(SPECIALS)]}")
        self.vocab = list(vocab)
        self.index = {w: i for i, w in enumerate(self.vocab)}
        self.max_len = max_len

    @classmethod
    def from_texts(cls, texts: Iterable[str], max_len: int = 16) -> "Tokenizer":
        seen: dict[str, None] = {}
        for t in texts:
            for w in words(t):
                seen.setdefault(w, None)
        return cls(SPECIALS + sorted(seen), max_len)

    def encode(self, text: str) -> list[int]:
        ids = [BOS] + [self.index.get(w, UNK) for w in words(text)] + [EOS]
        return ids[: self.max_len]

    def batch(self, texts: list[str]) -> torch.Tensor:
        """(B, max_len) int64, right-padded with <pad>."""
        out = torch.full((len(texts), self.max_len), PAD, dtype=torch.long)
        for i, t in enumerate(texts):
            ids = self.encode(t)
            out[i, : len(ids)] = torch.tensor(ids)
        return out

    def decode(self, ids: Iterable[int]) -> str:
        return " ".join(self.vocab[i] for i in ids if i not in (PAD, BOS, EOS))

    def to_dict(self) -> dict:
        return {"vocab": self.vocab, "max_len": self.max_len}

    @classmethod
    def from_dict(cls, d: dict) -> "Tokenizer":
        return cls(d["vocab"], d["max_len"])
