"""Defaults of the stats jobs that the CLI's parser shows, without importing polars.

``roadtwin.stats.shift`` and ``roadtwin.stats.table2`` import them from here (same names), so
building the parser of ``roadtwin`` (every command) does not pay polars' import (~0.6 s).
"""

#: Default PLC variable and threshold of "cutting" (issue 12: cutting motor current).
CUTTING_VAR = "cutter_current_a"
CUTTING_ABOVE = 10.0
#: Largest interval between the two reference samples a pose is interpolated between (s).
MAX_REF_GAP_S = 1.0
