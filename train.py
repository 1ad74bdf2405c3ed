"""Train a seqrl head offline: `python train.py --dataset SRC --out DIR [options]` (same as `seqrl train`)."""

import sys

from seqrl.cli import main

if __name__ == "__main__":
    sys.exit(main(["train", *sys.argv[1:]], prog="train.py"))
