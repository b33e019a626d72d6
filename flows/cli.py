"""Small command-line helpers around the flows: `python -m flows.cli has-model --profile smoke`."""
from __future__ import annotations

import argparse
import sys

from sentinel import tracking
from sentinel.config import loop_profile


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m flows.cli")
    sub = ap.add_subparsers(dest="cmd", required=True)
    hm = sub.add_parser("has-model", help="exit 0 if the profile's registered model has its deployed alias")
    hm.add_argument("--profile", default="default")
    args = ap.parse_args(argv)
    if args.cmd == "has-model":
        cfg = loop_profile(args.profile).tracking
        return 0 if tracking.has_alias(tracking.connect(cfg), cfg) else 1
    return 2


if __name__ == "__main__":
    sys.exit(main())
