"""Data: recording expert demonstrations (on the desk or calvin_env) in CALVIN's on-disk layout, and reading them back."""
