"""MPEG-4 facial feature points (filled in by the foundation work)."""

__all__: list[str] = []
