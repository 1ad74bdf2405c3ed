"""Evaluate a saved model: `python eval.py MODEL --target R [options]` (same as `seqrl eval`)."""

import sys

from seqrl.cli import main

if __name__ == "__main__":
    sys.exit(main(["eval", *sys.argv[1:]], prog="eval.py"))
