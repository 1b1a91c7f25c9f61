"""Instruction tokenisation: SigLIP's tokenizer (``from_pretrained``) or a small built-in word tokenizer.

The word tokenizer covers every word the task synthesizer can produce (phrasings, colours, items, sides),
so tiny CPU configurations run without downloads; with real SigLIP weights use
``transformers.AutoTokenizer.from_pretrained(model_id_or_dir)`` through :func:`load_tokenizer`.
"""

from __future__ import annotations

import re
from pathlib import Path

import torch

PAD, UNK = 0, 1


def task_vocabulary() -> list[str]:
    """Every word of the synthesizer's instructions, sorted."""
    from physiflow.motion.synth import COLORS, ITEMS
    from physiflow.motion.tasks import TASK_SPECS

    words = {w for spec in TASK_SPECS.values() for p in spec.phrasings
             for w in _words(p.replace("{", " ").replace("}", " "))}
    return sorted(words | set(COLORS) | set(ITEMS) | {"left", "right", "chair"})


def check_texts(texts: list[str]) -> None:
    """A ``ValueError`` naming the instruction when one is empty."""
    empty = [i for i, t in enumerate(texts) if not t or not t.strip()]
    if empty:
        raise ValueError(f"instruction: empty text at batch positions {empty}")


def _words(text: str) -> list[str]:
    return re.findall(r"[a-z]+", text.lower())


class WordTokenizer:
    """Lower-case word tokenizer: ``tokenizer(texts, max_length) -> {"input_ids", "attention_mask"}``."""

    def __init__(self, vocabulary: list[str] | None = None):
        self.vocabulary = vocabulary or task_vocabulary()
        self.ids = {w: i + 2 for i, w in enumerate(self.vocabulary)}

    @property
    def vocab_size(self) -> int:
        return len(self.vocabulary) + 2

    def __call__(self, texts: list[str], *, max_length: int = 16) -> dict[str, torch.Tensor]:
        check_texts(texts)
        ids = torch.full((len(texts), max_length), PAD, dtype=torch.long)
        for row, text in enumerate(texts):
            tokens = [self.ids.get(w, UNK) for w in _words(text)][:max_length]
            ids[row, : len(tokens)] = torch.tensor(tokens)
        return {"input_ids": ids, "attention_mask": (ids != PAD).long()}


def load_tokenizer(pretrained: str | Path | None):
    """SigLIP's tokenizer for ``pretrained`` (padding to max length), or the :class:`WordTokenizer`."""
    if pretrained is None:
        return WordTokenizer()
    from transformers import AutoTokenizer

    tokenizer = AutoTokenizer.from_pretrained(str(pretrained))

    def encode(texts: list[str], *, max_length: int = 16) -> dict[str, torch.Tensor]:
        check_texts(texts)
        out = tokenizer(texts, padding="max_length", truncation=True, max_length=max_length, return_tensors="pt")
        mask = out.get("attention_mask", out["input_ids"] != 0)
        return {"input_ids": out["input_ids"], "attention_mask": mask.long()}

    return encode
