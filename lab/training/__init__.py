"""Training and export of LLFE models (needs the ``train`` extra: torch)."""
