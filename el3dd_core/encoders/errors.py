"""``EncoderError``: its own module so that every encoder module can raise it without importing another."""


class EncoderError(RuntimeError):
    """An encoder that cannot be loaded; the message says what to install or pass instead."""
