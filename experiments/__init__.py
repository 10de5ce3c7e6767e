"""The experiment machinery and the studies: the run store, the paper's claims and their verdicts,
the tables and figures, the sensitivity and budget studies and the benchmark.  A reader of the
method never needs to open this package; a reader of the verdicts starts here (claims.py).
"""
