"""Entry point of the `fbfm` console script."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in ("eval",):
        print("usage: fbfm eval", file=sys.stderr)
        return 2
    from fbfm_jax.apps import core_demo

    return core_demo.main(argv[1:])


if __name__ == "__main__":
    raise SystemExit(main())
