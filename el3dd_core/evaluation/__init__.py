"""Evaluation: CALVIN's long-horizon protocol on the desk or calvin_env."""
