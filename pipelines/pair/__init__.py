"""annotate pair: the labelling job for one reference / query / auxiliary triple."""
