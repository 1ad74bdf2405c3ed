"""One evaluator over the small Policy interface."""
