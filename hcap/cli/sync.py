"""``hcap sync``: placeholder registration until the sync command lands."""


def register(sub) -> None:  # replaced by the sync implementation
    pass
