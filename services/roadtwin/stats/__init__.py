"""Statistics jobs (polars, lazy): the paper's Table 2, shift reports, positioning health.

``roadtwin stats ...`` (roadtwin.stats.jobs) over the twin store (MySQL, SQLite) or MCAP
archives (roadtwin.stats.sources). docs/stats.md describes every figure.
"""
