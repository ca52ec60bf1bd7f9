"""Instructions as the policy sees them: bytes in the observation, words through a tokenizer.

An instruction-conditioned policy reads its task instruction from the state observation:
the env appends the instruction's UTF-8 bytes, zero-padded to :data:`INSTRUCTION_BYTES`
(:func:`encode_bytes`), so every stored rollout records what the policy was told, and
collection, replay, the LLMD fit and the policy server carry it without an extra key. The
policy decodes the bytes (:func:`decode_bytes`) and splits them into words with a
:class:`WordTokenizer` built offline from the training instructions.

The tokenizer is word-level: lower-case words and punctuation marks, each known word one id,
every unknown word the explicit unknown token :data:`UNK` (counted, so a report can say how
many words of a suite the policy has never seen). Id 0 is padding.

Example:
    >>> tok = WordTokenizer.build(["pick up the cube", "push the cube"], max_words=6)
    >>> tok.encode("push the red cube")
    [4, 5, 1, 2, 0, 0]
    >>> tok.unknown_words("push the red cube")
    ['red']
    >>> decode_bytes(encode_bytes("push the cube"))
    'push the cube'
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import torch

__all__ = [
    "INSTRUCTION_BYTES",
    "PAD",
    "UNK",
    "Conditioning",
    "WordTokenizer",
    "decode_bytes",
    "encode_bytes",
    "split_words",
]

INSTRUCTION_BYTES = 96
"""Bytes of the instruction field the env appends to the state observation."""

PAD = 0
"""Token id of padding (after the last word)."""
UNK = 1
"""Token id of every word outside the vocabulary."""
_FIRST_WORD = 2

_WORD = re.compile(r"\w+|[^\w\s]")


def split_words(text: str) -> list[str]:
    """The words and punctuation marks of ``text``, lower-cased.

    Example:
        >>> split_words("Pick up the RED cube, then lift it.")
        ['pick', 'up', 'the', 'red', 'cube', ',', 'then', 'lift', 'it', '.']
    """
    return _WORD.findall(text.lower())


def encode_bytes(text: str, size: int = INSTRUCTION_BYTES) -> torch.Tensor:
    """``text`` as ``[size]`` float32 UTF-8 byte values, zero-padded (what the env appends).

    Raises:
        ValueError: if ``text`` encodes to more than ``size`` bytes, or holds a NUL byte
            (the padding).
    """
    if not isinstance(text, str):
        raise ValueError(f"an instruction must be a str, got {type(text).__name__}")
    raw = text.encode("utf-8")
    if b"\0" in raw:
        raise ValueError(f"instruction {text!r} holds a NUL character (the padding byte)")
    if len(raw) > size:
        raise ValueError(
            f"instruction {text!r} is {len(raw)} UTF-8 bytes, more than the observation's "
            f"instruction field holds ({size})"
        )
    out = torch.zeros(size, dtype=torch.float32)
    if raw:
        out[: len(raw)] = torch.tensor(list(raw), dtype=torch.float32)
    return out


def decode_bytes(values: torch.Tensor) -> str:
    """The instruction of one ``[size]`` byte field (inverse of :func:`encode_bytes`).

    Raises:
        ValueError: if a value is not a byte (an integer in 0..255), or the bytes are not
            UTF-8: the observation does not hold an instruction field there.
    """
    v = values.detach().reshape(-1).to(torch.float64).cpu()
    ints = v.round()
    if bool(((ints != v) | (ints < 0) | (ints > 255)).any()):
        raise ValueError(
            "the observation's instruction field holds values that are not bytes: was the "
            "env built with the policy's instruction conditioning (make_env(..., "
            "conditioning=...))?"
        )
    raw = bytes(int(b) for b in ints.tolist()).rstrip(b"\0")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ValueError(f"the observation's instruction field is not UTF-8: {err}") from None


@dataclass(frozen=True)
class Conditioning:
    """What an instruction-conditioned policy needs of the env's observation: the state
    zero-padded to ``state_dim`` (one size for every task of a multi-task policy), then the
    instruction's ``instruction_bytes`` bytes (see :func:`encode_bytes`)."""

    state_dim: int
    instruction_bytes: int = INSTRUCTION_BYTES

    def __post_init__(self) -> None:
        for name in ("state_dim", "instruction_bytes"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")

    @property
    def obs_dim(self) -> int:
        return self.state_dim + self.instruction_bytes

    def observation(self, state: torch.Tensor, instruction: str) -> torch.Tensor:
        """``[..., obs_dim]``: ``state`` ``[..., d]`` (``d <= state_dim``) zero-padded, then
        the instruction's bytes.

        Raises:
            ValueError: if the state is larger than ``state_dim``.
        """
        d = state.shape[-1]
        if d > self.state_dim:
            raise ValueError(
                f"a state of {d} dimensions is larger than the policy's state_dim "
                f"({self.state_dim}): the policy was not trained on this task's observations"
            )
        lead = state.shape[:-1]
        field = encode_bytes(instruction, self.instruction_bytes).to(state)
        pad = state.new_zeros(*lead, self.state_dim - d)
        return torch.cat([state, pad, field.expand(*lead, -1)], dim=-1)


@dataclass(frozen=True)
class WordTokenizer:
    """A word-level tokenizer with a fixed vocabulary and a fixed number of token slots.

    Args:
        vocabulary: the known words, in id order (ids from 2; 0 is padding, 1 unknown).
        max_words: token slots; a longer instruction is refused, not truncated.
    """

    vocabulary: tuple[str, ...]
    max_words: int

    def __post_init__(self) -> None:
        if isinstance(self.max_words, bool) or not isinstance(self.max_words, int):
            raise ValueError(f"max_words must be a positive int, got {self.max_words!r}")
        if self.max_words < 1:
            raise ValueError(f"max_words must be a positive int, got {self.max_words!r}")
        if len(set(self.vocabulary)) != len(self.vocabulary):
            raise ValueError("the vocabulary lists a word twice")
        bad = [w for w in self.vocabulary if split_words(w) != [w]]
        if bad:
            raise ValueError(f"vocabulary entries must be single lower-case words, got {bad!r}")
        object.__setattr__(
            self, "_ids", {w: i + _FIRST_WORD for i, w in enumerate(self.vocabulary)}
        )

    @classmethod
    def build(cls, instructions: Iterable[str], max_words: int = 16) -> WordTokenizer:
        """The vocabulary of ``instructions`` (sorted words), deterministic in its input set."""
        words: set[str] = set()
        for text in instructions:
            words.update(split_words(text))
        return cls(tuple(sorted(words)), max_words)

    @property
    def vocab_size(self) -> int:
        """Embedding rows: the words plus padding and the unknown token."""
        return len(self.vocabulary) + _FIRST_WORD

    def encode(self, text: str) -> list[int]:
        """``max_words`` token ids of ``text`` (unknown words are :data:`UNK`, then padding).

        Raises:
            ValueError: if ``text`` has more words than ``max_words``.
        """
        words = split_words(text)
        if len(words) > self.max_words:
            raise ValueError(
                f"instruction {text!r} has {len(words)} words, more than the policy's text "
                f"encoder takes (max_words={self.max_words})"
            )
        ids: dict[str, int] = self._ids  # type: ignore[attr-defined]
        out = [ids.get(w, UNK) for w in words]
        return out + [PAD] * (self.max_words - len(out))

    def unknown_words(self, text: str) -> list[str]:
        """The words of ``text`` outside the vocabulary (what :meth:`encode` maps to UNK)."""
        ids: dict[str, int] = self._ids  # type: ignore[attr-defined]
        return [w for w in split_words(text) if w not in ids]

    def encode_batch(self, texts: Sequence[str]) -> torch.Tensor:
        """``[len(texts), max_words]`` int64 token ids."""
        return torch.tensor([self.encode(t) for t in texts], dtype=torch.int64).reshape(
            len(texts), self.max_words
        )

    def encode_fields(self, fields: torch.Tensor) -> torch.Tensor:
        """Token ids ``[B, max_words]`` of ``[B, INSTRUCTION_BYTES]`` byte fields.

        Each distinct field is decoded and tokenized once (a batch of replayed samples repeats
        one observation's instruction many times).
        """
        if fields.ndim != 2:
            raise ValueError(f"byte fields must be [B, bytes], got {tuple(fields.shape)}")
        unique, inverse = torch.unique(fields.detach().cpu(), dim=0, return_inverse=True)
        ids = self.encode_batch([decode_bytes(row) for row in unique])
        return ids[inverse].to(fields.device)
