"""One module per head; `seqrl.heads` maps names to them."""
