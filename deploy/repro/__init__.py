"""The reproduction pipeline behind `dsarsa figures`, one module per job.

specs    the figure table: curves with stable ids, budgets, resolved configs
running  the pool of runs, the diagnostics (observers on run_once), the timing
metrics  the measured numbers, pure functions of records and observations
summary  summary.json's top level (the code's provenance, the budget) and one figure's
         entry: drawn (plots) and measured (metrics)
plots    the PNGs and their CSVs (matplotlib, Agg)
rules    the verdict rules, one pure function per claim
report   the markdown report, rendered from the summary
"""
