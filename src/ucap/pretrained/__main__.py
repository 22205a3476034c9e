"""``python -m ucap.pretrained build|verify``: build the shipped pretrained models, or check them."""

from __future__ import annotations

import argparse
import sys

from ucap.core.errors import UcapError


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ucap.pretrained", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("build", help="train (or reuse) the quick-scale stages and write fp16 weights + manifest")
    p.add_argument("--level", default="goto-distractor")
    p.add_argument("--preset", default="quick", help="reproduction run scale whose stages to train")
    p.add_argument("--out", required=True, help="where the set goes, e.g. src/ucap/pretrained/goto-distractor")
    p.add_argument("--work", required=True, help="stage cache (the --out of `ucap reproduce` reuses it)")
    p.add_argument("--workers", type=int, default=2, help="stages run in parallel")
    p = sub.add_parser("verify", help="check every shipped file against its manifest")
    p.add_argument("name", nargs="?", help="a set (default: all)")
    args = parser.parse_args(argv)
    try:
        if args.command == "build":
            from ucap.experiments.pretrained import build

            print(build(args.level, args.out, args.work, preset=args.preset, workers=args.workers))
        else:
            from ucap.core.pretrained import PREFIX, available, verify

            for name in [args.name] if args.name else available():
                verify(name)
                print(f"{PREFIX}{name}: every file matches its SHA-256")
    except UcapError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
