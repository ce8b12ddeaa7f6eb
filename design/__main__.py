"""``python -m design ...``: the same as ``softctl design ...`` (same options, output, errors
and exit statuses: one line ``softctl: error: ...`` and status 2 for a bad study)."""
from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> None:
    from softctl.cli.main import main as softctl_main

    softctl_main(["design", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    main()
