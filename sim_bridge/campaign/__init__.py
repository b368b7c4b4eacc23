"""`mars campaign`: Monte Carlo flights on dask.distributed.

A campaign file (`spec`) names fixed `mars run` options and distributions to sample per run;
each run is one in-process closed loop, deterministic from its seed, submitted to a Dask
cluster (`runner`); results stream to a CSV as they finish and the report (`report`) gives the
crash rate with its confidence interval, error percentiles and the worst runs, each with the
one `mars run` line that flies it again.
"""
