"""The application layer: wires the library's stages into the user's commands.

``animate`` (speech file to face outputs), ``demo`` (the built-in showcase) and ``cli`` (the
``talkface`` command) are the only modules that know every stage; nothing below this package
imports it (``tests/test_architecture.py`` enforces the layering).
"""
