"""``python -m talkface.cli``: kept as an alias of :mod:`talkface.app.cli`."""

from talkface.app.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
