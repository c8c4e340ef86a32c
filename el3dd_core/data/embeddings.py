"""Instruction embeddings stored beside the episodes: ``DST/embeddings/<encoder>.h5``.

Each file holds one encoder's features for every unique instruction, keyed by the exact text
(``texts``) and the encoder (attribute ``encoder_id``): pooled S-BERT vectors ``features``
(N, D), or CLIP per-token ``features`` (N, L, D) with ``mask`` (N, L).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import h5py
import numpy as np

from el3dd_core.io import atomic_path


def embedding_file(dst: Path, encoder_id: str) -> Path:
    return Path(dst) / "embeddings" / (re.sub(r"[^A-Za-z0-9_.-]+", "_", encoder_id) + ".h5")


def write_embeddings(dst: Path, encoder, texts: list[str]) -> Path:
    """Compute and store; a file already holding exactly these texts for this encoder is kept."""
    texts = sorted(set(texts))
    path = embedding_file(dst, encoder.encoder_id)
    if path.exists():
        with h5py.File(path, "r") as h:
            if h.attrs.get("encoder_id") == encoder.encoder_id and [t.decode() for t in h["texts"][:]] == texts:
                return path
    if hasattr(encoder, "encode_tokens"):
        feats, mask = encoder.encode_tokens(texts)
    else:
        feats, mask = encoder.encode(texts), None
    with atomic_path(path, ".h5") as tmp:
        with h5py.File(tmp, "w") as h:
            h.attrs["encoder_id"] = encoder.encoder_id
            h.attrs["encoder_spec"] = json.dumps(getattr(encoder, "spec", {}))
            h.create_dataset("texts", data=np.array([t.encode() for t in texts], dtype=h5py.string_dtype()))
            h.create_dataset("features", data=feats.astype(np.float32))
            if mask is not None:
                h.create_dataset("mask", data=mask.astype(bool))
    return path


def read_embeddings(path: Path) -> tuple[str, dict[str, np.ndarray], dict[str, np.ndarray] | None]:
    """(encoder_id, text -> features, text -> mask or None)."""
    with h5py.File(path, "r") as h:
        texts = [t.decode() if isinstance(t, bytes) else str(t) for t in h["texts"][:]]
        feats = h["features"][:]
        masks = h["mask"][:] if "mask" in h else None
        enc = str(h.attrs["encoder_id"])
    return enc, dict(zip(texts, feats)), (dict(zip(texts, masks)) if masks is not None else None)


def read_encoder_spec(path: Path) -> dict:
    with h5py.File(path, "r") as h:
        return json.loads(h.attrs.get("encoder_spec", "{}"))
