"""``python -m surgical3d ...``: the same command line as the ``surgical3d`` script."""

from .cli import main

if __name__ == "__main__":
    main()
