"""emqa storage."""

__all__: list[str] = []
