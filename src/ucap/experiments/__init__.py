"""Reproducing the paper: cached stages, executors, and the Table 1 / Figure 1 / NFE pipelines."""
