"""Prompt tokenizers: a built-in offline byte-level one and PaliGemma's SentencePiece.

pi0.5 feeds the robot state to the model only through text: each (normalized, [-1, 1])
state value is discretized into one of 256 bins and written into the prompt,

    "Task: <instruction>, State: <b_0> <b_1> ...;\\nAction: "

prefixed with BOS, padded with id 0 (and masked) up to ``max_len``. Without a state the
prompt is the cleaned instruction followed by a newline.

Byte-level ids follow Gemma's special ids: 0 = pad, 1 = eos, 2 = bos, then byte b -> b + 3
(vocabulary 259; the ``tiny``/``small`` presets use 264 rows).
"""

from __future__ import annotations

import os
import warnings
from typing import Optional, Sequence

import numpy as np

PAD_ID, EOS_ID, BOS_ID = 0, 1, 2
STATE_BINS = 256


class ByteTokenizer:
    """UTF-8 bytes shifted past the special ids. Needs no files."""

    vocab_size = 259
    pad_id, eos_id, bos_id = PAD_ID, EOS_ID, BOS_ID

    def encode(self, text: str, *, add_bos: bool = False) -> list[int]:
        ids = [b + 3 for b in text.encode("utf-8")]
        return [BOS_ID, *ids] if add_bos else ids

    def decode(self, ids: Sequence[int]) -> str:
        return bytes(int(i) - 3 for i in ids if int(i) >= 3).decode("utf-8", errors="replace")


class SentencePieceTokenizer:
    """PaliGemma's SentencePiece model (vocabulary 257,152), for openpi checkpoints.

    Needs the ``sentencepiece`` package and the model file (e.g. ``paligemma_tokenizer.model``);
    nothing is downloaded.
    """

    def __init__(self, model_path: str):
        try:
            import sentencepiece  # noqa: PLC0415
        except ImportError as e:  # pragma: no cover - depends on the environment
            raise ImportError(
                "SentencePieceTokenizer needs the `sentencepiece` package (pip install sentencepiece); "
                "use ByteTokenizer for an offline tokenizer"
            ) from e
        if not os.path.isfile(model_path):
            raise FileNotFoundError(
                f"SentencePiece model file {model_path!r} not found; pass the path of PaliGemma's "
                "tokenizer model (it is not downloaded), or use ByteTokenizer"
            )
        self._sp = sentencepiece.SentencePieceProcessor(model_file=model_path)
        self.vocab_size = self._sp.get_piece_size()
        self.pad_id, self.eos_id, self.bos_id = PAD_ID, self._sp.eos_id(), self._sp.bos_id()

    def encode(self, text: str, *, add_bos: bool = False) -> list[int]:
        ids = list(self._sp.encode(text))
        return [self.bos_id, *ids] if add_bos else ids

    def decode(self, ids: Sequence[int]) -> str:
        return self._sp.decode([int(i) for i in ids if int(i) != PAD_ID])


def get_tokenizer(kind: str = "byte", model_path: Optional[str] = None):
    """``"byte"`` (default) or ``"sentencepiece"`` (needs ``model_path``)."""
    if kind == "byte":
        return ByteTokenizer()
    if kind == "sentencepiece":
        if model_path is None:
            raise ValueError("the sentencepiece tokenizer needs model_path")
        return SentencePieceTokenizer(model_path)
    raise ValueError(f"tokenizer kind must be 'byte' or 'sentencepiece', got {kind!r}")


def discretize_state(state) -> np.ndarray:
    """Normalized state in [-1, 1] (any shape) to integer bins 0..255 (pi0.5's rule)."""
    state = np.asarray(state, np.float64)
    bins = np.linspace(-1.0, 1.0, STATE_BINS + 1)[:-1]
    return (np.digitize(state, bins=bins) - 1).astype(np.int32)


def format_prompt(text: str, state=None) -> str:
    """pi0.5's prompt text (the BOS is added by the tokenizer)."""
    cleaned = text.strip().replace("_", " ").replace("\n", " ")
    if state is None:
        return cleaned + "\n"
    state_str = " ".join(str(int(b)) for b in discretize_state(np.ravel(state)))
    return f"Task: {cleaned}, State: {state_str};\nAction: "


def tokenize_prompt(text: str, state=None, *, max_len: int, tokenizer=None) -> tuple[np.ndarray, np.ndarray]:
    """Tokenizes one prompt (optionally with the discretized state) to fixed length.

    Args:
      text: the task instruction.
      state: optional (S,) normalized state in [-1, 1] (pad to 32 dims beforehand if you
        want pi0.5's exact prompt; the padding zeros then appear as bin 128).
      max_len: output length; longer prompts are truncated with a warning.
      tokenizer: ByteTokenizer (default) or SentencePieceTokenizer.
    Returns:
      ids (max_len,) int32, mask (max_len,) bool (True on real tokens).
    """
    tokenizer = tokenizer or ByteTokenizer()
    if state is None:
        ids = tokenizer.encode(text.strip().replace("_", " ").replace("\n", " "), add_bos=True) + tokenizer.encode("\n")
    else:
        ids = tokenizer.encode(format_prompt(text, state), add_bos=True)
    if len(ids) > max_len:
        warnings.warn(f"prompt of {len(ids)} tokens truncated to max_len={max_len}", stacklevel=2)
        ids = ids[:max_len]
    n = len(ids)
    out = np.full((max_len,), PAD_ID, np.int32)
    out[:n] = ids
    mask = np.zeros((max_len,), bool)
    mask[:n] = True
    return out, mask


def tokenize_batch(texts: Sequence[str], states=None, *, max_len: int, tokenizer=None):
    """Batched :func:`tokenize_prompt`: ids (B, max_len) int32, mask (B, max_len) bool."""
    states = [None] * len(texts) if states is None else list(states)
    pairs = [tokenize_prompt(t, s, max_len=max_len, tokenizer=tokenizer) for t, s in zip(texts, states)]
    return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])
