"""The processes of a lab: one table of the services' command lines (:mod:`lightdome.stack.commands`) and
one supervisor that runs them (:mod:`lightdome.stack.supervisor`).

``lightdome up``, ``lightdome capture``, the tests that start real services and ``docker-compose.yml``
(checked by ``tests/system/test_compose.py``) all take their command lines from the table. This package
knows command lines and processes, never the services' code: it imports only ``lightdome.models``, so
every layer above may use it (see the import-linter contracts in ``pyproject.toml``).
"""
