"""Placeholder registration until this command group lands."""


def register(sub) -> None:  # replaced by the implementation
    pass
