"""``python -m vmap_slam`` — the same as the ``vmap-slam`` console script (see :mod:`vmap_slam.cli`)."""

from .cli import entry

if __name__ == "__main__":
    entry()
