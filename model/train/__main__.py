"""``python -m model.train``: see :mod:`model.train.cli`."""

from model.train.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
