"""``python -m scalescope`` and the ``scalescope`` command of an installed wheel: the click CLI (``cli``),
after :mod:`scalescope` made the core names importable."""

from __future__ import annotations

import scalescope  # noqa: F401  (installs the core import hook first)


def main() -> None:
    from cli import main as cli_main

    cli_main()


if __name__ == "__main__":
    main()
