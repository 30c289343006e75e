-- Outages on the record (issue 22): plc-collector stores a sample of quality 'bad' without
-- values (flag no_communication) when it loses the PLC, and the first sample after the
-- reconnection ends it. One row per outage: from a bad sample that follows a sample that was
-- not bad (or none) to the next good sample (NULL while it lasts). SQLite twin:
-- ../sqlite/0008_plc_outage.sql.
CREATE OR REPLACE VIEW v_plc_outage AS
SELECT b.site, b.machine, b.t_utc AS outage_start, b.t_ns AS start_ns,
       (SELECT MIN(g.t_utc) FROM plc_sample g WHERE g.site = b.site AND g.machine = b.machine
          AND g.t_ns > b.t_ns AND g.quality = 'good') AS outage_end,
       ((SELECT MIN(g.t_ns) FROM plc_sample g WHERE g.site = b.site AND g.machine = b.machine
          AND g.t_ns > b.t_ns AND g.quality = 'good') - b.t_ns) / 1e9 AS outage_s,
       b.flags_json
FROM (SELECT site, machine, t_ns, t_utc, quality, flags_json,
             LAG(quality) OVER (PARTITION BY site, machine ORDER BY t_ns) AS prev_quality
      FROM plc_sample) b
WHERE b.quality = 'bad' AND (b.prev_quality IS NULL OR b.prev_quality <> 'bad');
