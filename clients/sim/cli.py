"""The ``kf-sim`` command (not yet built)."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    """Say clearly that this command is not built yet; exit 2."""
    print("kf-sim: not yet implemented", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
