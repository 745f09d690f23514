"""emqa models."""

__all__: list[str] = []
