"""``python -m model.evaluate``: see :mod:`model.evaluate.cli`."""

from model.evaluate.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
