"""The synthetic world: procedural houses, furniture, a headless renderer, tours, ground truth and
the question engine (the paper's dataset engine, Sec. 3)."""

__all__: list[str] = []
