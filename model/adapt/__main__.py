"""``python -m model.adapt``: see :mod:`model.adapt.cli`."""

from model.adapt.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
