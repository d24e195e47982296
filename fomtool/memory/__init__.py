"""FO memory: tokens, the memory bank, one-vs-rest registration, learned baselines."""
