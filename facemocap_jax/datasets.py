"""Embedded synthetic face and loaders for the public data (filled in by the foundation work)."""

__all__: list[str] = []
