"""Data: recording desk demonstrations in CALVIN's on-disk layout."""
