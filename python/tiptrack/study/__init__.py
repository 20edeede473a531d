"""Accuracy studies (``tiptrack sweep``): a grid of scenario points × seeds × methods, run on local
threads or a Dask cluster, cached per (point, seed, method), written as a tidy table and a report.

- ``grid``: ``--vary`` specs → scenario points, each checked by the engine's scenario parser;
- ``cache``: one file per (point, seed) holding its methods' rows, so a sweep resumes;
- ``run``: chunks of seeds on threads or Dask workers, results placed by key, never by arrival;
- ``table``: the rows as Parquet and CSV, and the per-point summary;
- ``report``: each metric against each varied key, one line per method, 95 % bands over seeds.
"""
