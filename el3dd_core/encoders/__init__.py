"""Frozen encoders: instruction text (CLIP per-token, S-BERT pooled)."""
