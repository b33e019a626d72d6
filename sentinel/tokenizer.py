"""Word-level tokenizer for instructions and thoughts (the compact stand-in for the VLM's tokenizer).

The vocabulary is stored in the checkpoint, so a policy always decodes with the words it was
trained on; unknown words map to <unk> rather than failing at deployment time. Besides
<pad>/<unk>/<bos>/<eos> it has <think> (starts reasoning) and one token per status, which
starts the thought of that status (and, in the w/o-SM ablation, is what the encoder predicts).
"""
from __future__ import annotations

import re
from collections.abc import Iterable

import torch

SPECIALS = ["<pad>", "<unk>", "<bos>", "<eos>", "<think>", "<initial>", "<normal>", "<new_subtask>", "<error>"]
PAD, UNK, BOS, EOS, THINK = range(5)
STATUS_TOKEN0 = 5
"""Token id of status 0 (envs.thoughts.STATUSES order): status s is token STATUS_TOKEN0 + s."""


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
    def from_texts(cls, texts: Iterable[str], max_len: int = 16) -> Tokenizer:
        seen: dict[str, None] = {}
        for t in texts:
            for w in words(t):
                seen.setdefault(w, None)
        return cls(SPECIALS + sorted(seen), max_len)

    def encode(self, text: str, max_len: int | None = None) -> list[int]:
        ids = [BOS] + self.ids(text) + [EOS]
        return ids[: max_len or self.max_len]

    def ids(self, text: str) -> list[int]:
        """Word ids of `text`, no <bos>/<eos>."""
        return [self.index.get(w, UNK) for w in words(text)]

    def batch(self, texts: list[str], max_len: int | None = None) -> torch.Tensor:
        """(B, max_len) int64, right-padded with <pad> (default length: the instruction length)."""
        n = max_len or self.max_len
        out = torch.full((len(texts), n), PAD, dtype=torch.long)
        for i, t in enumerate(texts):
            ids = self.encode(t, n)
            out[i, : len(ids)] = torch.tensor(ids)
        return out

    def fixed(self, text: str, length: int, eos: bool = False) -> torch.Tensor:
        """(length,) word ids of `text` (thought memory / thought targets): no <bos>, cut to fit,
        then <eos> if asked, right-padded with <pad>; the empty text is all <pad>."""
        ids = self.ids(text)[: length - int(eos)] + ([EOS] if eos else [])
        out = torch.full((length,), PAD, dtype=torch.long)
        out[: len(ids)] = torch.tensor(ids, dtype=torch.long)
        return out

    def decode(self, ids: Iterable[int]) -> str:
        """Text of `ids` up to the first <eos>, special tokens dropped."""
        out = []
        for i in ids:
            i = int(i)
            if i == EOS:
                break
            if i >= len(SPECIALS):
                out.append(self.vocab[i])
            elif i == UNK:
                out.append("<unk>")
        return " ".join(out)

    def to_dict(self) -> dict:
        return {"vocab": self.vocab, "max_len": self.max_len}

    @classmethod
    def from_dict(cls, d: dict) -> Tokenizer:
        return cls(d["vocab"], d["max_len"])
