"""python -m seqrl: the seqrl command."""

from seqrl.cli import entry

entry()
