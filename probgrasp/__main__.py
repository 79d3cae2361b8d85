"""``python -m probgrasp ...``: the same command line as the ``probgrasp`` console script."""

from probgrasp.cli import console

if __name__ == "__main__":  # pragma: no cover
    console()
