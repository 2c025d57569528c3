"""Mission evaluation: run the stack, score it against simulator ground truth, report."""
