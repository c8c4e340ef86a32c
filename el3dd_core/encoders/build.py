"""Building the encoders ``el3dd preprocess`` runs, from their names: text encoders and a frozen image trunk.

Loaded before any conversion starts, so a missing model costs a one-line error, not a half-converted dataset.
"""

from __future__ import annotations

TEXT_ENCODERS = ("sbert", "clip")
CLIP_LEVELS = ("res3", "res4", "res5")  # the CLIP ResNet levels 3DDA's FPN reads


def text_encoder_names(names: str) -> list[str]:
    """``names``: a comma list of sbert, clip, or "none"; checked before anything is read or loaded."""
    from el3dd_core.encoders.errors import EncoderError

    chosen = [] if names == "none" else [n.strip() for n in names.split(",") if n.strip()]
    unknown = [n for n in chosen if n not in TEXT_ENCODERS]
    if unknown:
        raise EncoderError(f"--text-encoders: unknown encoder(s) {', '.join(unknown)} (choose from sbert, clip, none)")
    return chosen


def text_encoders(names: str, sbert_model: str, clip_model: str = "ViT-B-32", clip_weights: str = "openai") -> tuple:
    """The encoders ``names`` lists, loaded. ``sbert_model`` may be a comma list ("minilm,mpnet"): each model
    is one S-BERT embedding of the dataset, so that a policy can read one as its text tokens and another as
    its S-BERT vector (``--set text_embedding=... --set sbert_embedding=...``). ``clip_weights`` "random":
    untrained (tests)."""
    from el3dd_core.encoders.errors import EncoderError
    from el3dd_core.encoders.text import ClipTextEncoder, load_sbert

    chosen = text_encoder_names(names)
    models = [m.strip() for m in sbert_model.split(",") if m.strip()]
    if "sbert" in chosen and (not models or len(set(models)) != len(models)):
        raise EncoderError(f"--sbert-model: give one model or a comma list of distinct models, got {sbert_model!r}")
    encoders = []
    for n in chosen:
        if n == "sbert":
            encoders.extend(load_sbert(m) for m in models)
        else:
            encoders.append(ClipTextEncoder(clip_model, None if clip_weights == "random" else clip_weights))
    return tuple(encoders)


def feature_trunk(name: str, weights: str, lseg_size: str = "full"):
    """-> (trunk, levels) of ``--feature-cache NAME``, or (None, ()) for "none". ``weights`` "random":
    untrained; lseg needs its checkpoint (LSeg has no published tag to fall back on)."""
    from el3dd_core.encoders.errors import EncoderError

    if name == "none":
        return None, ()
    w = None if weights == "random" else weights
    if name == "lseg":
        from el3dd_core.encoders.lseg import LSegTrunk

        if w == "openai":
            raise EncoderError("--feature-cache lseg: give the LSeg checkpoint with --feature-weights (or 'random')")
        trunk = LSegTrunk(w, lseg_size)
        return trunk, trunk.LEVELS
    from el3dd_core.encoders.image import ClipResNetTrunk

    return ClipResNetTrunk(name, w), CLIP_LEVELS
