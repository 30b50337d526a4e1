"""Run output: the merge of per-process records, the summary, the time series, the plots and
``verify``."""
