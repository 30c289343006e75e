-- roadtwin twin-store schema, version 0002, SQLite dialect: tables and views for people.
-- Same tables, views and view columns as ../mysql/0002_people.sql (tests/test_views_schema.py
-- checks it); the comments there describe each one. Differences: no partitions, so the
-- time-series primary keys stay as in 0001; JSON and time functions in SQLite's spelling
-- (json_type, julianday); t_utc is 'YYYY-MM-DD HH:MM:SS.ffffff' text.
-- Statements are separated by a semicolon at the end of a line (the migration runner's rule).

CREATE INDEX IF NOT EXISTS ix_tag_fix_tag_time ON tag_fix (site, tag, t_utc);

CREATE TABLE IF NOT EXISTS health_history (
  site          TEXT    NOT NULL,
  service       TEXT    NOT NULL,
  instance      TEXT    NOT NULL,
  t_ns          INTEGER NOT NULL,
  t_utc         TEXT    NOT NULL,
  status        TEXT    NOT NULL,
  uptime_s      REAL    NOT NULL,
  counters_json TEXT    NOT NULL,
  PRIMARY KEY (site, service, instance, t_ns)
) STRICT;
CREATE INDEX IF NOT EXISTS ix_health_history_time ON health_history (site, t_utc);

CREATE TABLE IF NOT EXISTS plc_tag (
  site         TEXT    NOT NULL,
  machine      TEXT    NOT NULL,
  name         TEXT    NOT NULL,
  unit         TEXT    NOT NULL,
  first_t_ns   INTEGER NOT NULL,
  PRIMARY KEY (site, machine, name)
) STRICT;

CREATE TABLE IF NOT EXISTS site_info (
  site              TEXT    NOT NULL,
  frame             TEXT    NOT NULL,
  description       TEXT    NOT NULL,
  axis_x0_m         REAL    NOT NULL,
  axis_y0_m         REAL    NOT NULL,
  axis_z0_m         REAL    NOT NULL,
  axis_ux           REAL    NOT NULL,
  axis_uy           REAL    NOT NULL,
  axis_grade        REAL    NOT NULL,
  axis_heading_deg  REAL    NOT NULL,
  axis_source       TEXT    NOT NULL,
  pose_gap_s        REAL    NOT NULL,
  timezone          TEXT    NOT NULL,
  written_t_ns      INTEGER NOT NULL,
  PRIMARY KEY (site)
) STRICT;

CREATE TABLE IF NOT EXISTS site_anchor (
  site         TEXT    NOT NULL,
  anchor       TEXT    NOT NULL,
  x_m          REAL    NOT NULL,
  y_m          REAL    NOT NULL,
  z_m          REAL    NOT NULL,
  in_site_file INTEGER NOT NULL,
  written_t_ns INTEGER NOT NULL,
  PRIMARY KEY (site, anchor)
) STRICT;

CREATE TABLE IF NOT EXISTS machine_tag (
  site         TEXT    NOT NULL,
  machine      TEXT    NOT NULL,
  tag          TEXT    NOT NULL,
  body_x_m     REAL    NOT NULL,
  body_y_m     REAL    NOT NULL,
  body_z_m     REAL    NOT NULL,
  in_site_file INTEGER NOT NULL,
  written_t_ns INTEGER NOT NULL,
  PRIMARY KEY (site, machine, tag)
) STRICT;

CREATE TABLE IF NOT EXISTS shift_calendar (
  site           TEXT    NOT NULL,
  start_utc      TEXT    NOT NULL,
  end_utc        TEXT    NOT NULL,
  start_ns       INTEGER NOT NULL,
  end_ns         INTEGER NOT NULL,
  shift_date     TEXT    NOT NULL,
  shift_name     TEXT    NOT NULL,
  utc_offset_min INTEGER NOT NULL,
  PRIMARY KEY (site, start_utc)
) STRICT;
CREATE INDEX IF NOT EXISTS ix_shift_calendar_end ON shift_calendar (site, end_utc);

CREATE VIEW IF NOT EXISTS v_pose AS
SELECT p.site, p.machine, p.t_utc AS time, p.t_ns, p.x_m, p.y_m, p.z_m,
       p.heading_deg, p.pitch_deg, p.roll_deg, p.fit_rms_m, p.quality, p.flags_json,
       CASE WHEN p.quality = 'ok' THEN 1 ELSE 0 END AS good,
       (p.x_m - s.axis_x0_m) * s.axis_ux + (p.y_m - s.axis_y0_m) * s.axis_uy AS along_axis_m,
       (p.y_m - s.axis_y0_m) * s.axis_ux - (p.x_m - s.axis_x0_m) * s.axis_uy AS lateral_dev_m,
       p.z_m - (s.axis_z0_m + ((p.x_m - s.axis_x0_m) * s.axis_ux
                + (p.y_m - s.axis_y0_m) * s.axis_uy) * s.axis_grade) AS vertical_dev_m,
       (p.heading_deg - s.axis_heading_deg)
         - 360.0 * ROUND((p.heading_deg - s.axis_heading_deg) / 360.0) AS heading_dev_deg
FROM machine_pose p JOIN site_info s ON s.site = p.site;

CREATE VIEW IF NOT EXISTS v_pose_speed AS
SELECT site, machine, time, t_ns, x_m, y_m, along_axis_m,
       (t_ns - LAG(t_ns) OVER w) / 1e9 AS dt_s,
       SQRT(POW(x_m - LAG(x_m) OVER w, 2) + POW(y_m - LAG(y_m) OVER w, 2)
            + POW(z_m - LAG(z_m) OVER w, 2)) / ((t_ns - LAG(t_ns) OVER w) / 1e9) AS speed_mps,
       (along_axis_m - LAG(along_axis_m) OVER w) / ((t_ns - LAG(t_ns) OVER w) / 1e9) AS advance_mps
FROM v_pose
WINDOW w AS (PARTITION BY site, machine ORDER BY t_ns);

CREATE VIEW IF NOT EXISTS v_pose_gap AS
SELECT g.site, g.machine, g.gap_start, g.gap_end, g.gap_s
FROM (SELECT site, machine, LAG(t_utc) OVER w AS gap_start, t_utc AS gap_end,
             (t_ns - LAG(t_ns) OVER w) / 1e9 AS gap_s
      FROM machine_pose WINDOW w AS (PARTITION BY site, machine ORDER BY t_ns)) g
JOIN site_info s ON s.site = g.site
WHERE g.gap_s > s.pose_gap_s;

CREATE VIEW IF NOT EXISTS v_tag_fix AS
SELECT f.site, f.tag, f.t_utc AS time, f.t_ns, f.x_m, f.y_m, f.z_m, f.n_anchors, f.residual_m,
       SQRT(f.cov_xx_m2 + f.cov_yy_m2 + f.cov_zz_m2) AS sigma_m, f.solver, f.filter_name,
       f.flags_json,
       CASE WHEN f.flags_json LIKE '%nlos%' THEN 1 ELSE 0 END AS nlos
FROM tag_fix f;

CREATE VIEW IF NOT EXISTS v_plc_value AS
SELECT s.site, s.machine, s.t_utc AS time, s.t_ns, t.name, t.unit,
       CASE json_type(s.values_json, '$."' || t.name || '"')
         WHEN 'integer' THEN CAST(json_extract(s.values_json, '$."' || t.name || '"') AS REAL)
         WHEN 'real' THEN CAST(json_extract(s.values_json, '$."' || t.name || '"') AS REAL)
         WHEN 'true' THEN 1.0
         WHEN 'false' THEN 0.0
         ELSE NULL END AS num_value,
       CASE json_type(s.values_json, '$."' || t.name || '"')
         WHEN 'true' THEN 1
         WHEN 'false' THEN 0
         ELSE NULL END AS bool_value,
       CASE json_type(s.values_json, '$."' || t.name || '"')
         WHEN 'text' THEN json_extract(s.values_json, '$."' || t.name || '"')
         ELSE NULL END AS text_value,
       s.quality
FROM plc_sample s
JOIN plc_tag t ON t.site = s.site AND t.machine = s.machine
WHERE json_type(s.values_json, '$."' || t.name || '"') IS NOT NULL;

CREATE VIEW IF NOT EXISTS v_health_history AS
SELECT site, service, instance, t_utc AS time, t_ns, status, uptime_s, counters_json,
       CASE WHEN status IN ('ok', 'degraded') THEN 1 ELSE 0 END AS up
FROM health_history;

CREATE VIEW IF NOT EXISTS v_freshness_service AS
SELECT site, service, instance, t_utc AS last_seen, status, uptime_s,
       (julianday('now') - julianday(t_utc)) * 86400.0 AS age_s
FROM health;

CREATE VIEW IF NOT EXISTS v_freshness_tag AS
SELECT l.site, l.tag, mt.machine, l.last_seen,
       (julianday('now') - julianday(l.last_seen)) * 86400.0 AS age_s
FROM (SELECT site, tag, MAX(t_utc) AS last_seen FROM tag_fix GROUP BY site, tag) l
LEFT JOIN machine_tag mt ON mt.site = l.site AND mt.tag = l.tag;

CREATE VIEW IF NOT EXISTS v_freshness_machine AS
SELECT site, machine, MAX(t_utc) AS last_seen,
       (julianday('now') - julianday(MAX(t_utc))) * 86400.0 AS age_s
FROM machine_pose GROUP BY site, machine;

CREATE VIEW IF NOT EXISTS v_shift AS
SELECT site, shift_date, shift_name, start_utc, end_utc, start_ns, end_ns, utc_offset_min,
       shift_date || ' ' || shift_name AS shift_label
FROM shift_calendar;

CREATE VIEW IF NOT EXISTS v_command AS
SELECT c.command_id, c.site, c.machine, c.t_utc AS time, c.t_ns, c.operator, c.target,
       c.value_json, c.reason,
       COALESCE(r.status, 'pending') AS outcome, r.t_utc AS outcome_time, r.message AS outcome_message,
       (r.t_ns - c.t_ns) / 1e9 AS latency_s,
       sc.shift_date, sc.shift_name
FROM machine_command c
LEFT JOIN command_result r ON r.command_id = c.command_id
  AND r.t_ns = (SELECT MAX(r2.t_ns) FROM command_result r2 WHERE r2.command_id = c.command_id)
LEFT JOIN shift_calendar sc ON sc.site = c.site AND sc.start_ns <= c.t_ns AND c.t_ns < sc.end_ns;

CREATE VIEW IF NOT EXISTS v_command_shift AS
SELECT site, machine, shift_date, shift_name, COUNT(*) AS commands,
       SUM(CASE WHEN outcome = 'executed' THEN 1 ELSE 0 END) AS executed,
       SUM(CASE WHEN outcome = 'rejected' THEN 1 ELSE 0 END) AS rejected,
       SUM(CASE WHEN outcome = 'failed' THEN 1 ELSE 0 END) AS failed,
       SUM(CASE WHEN outcome = 'pending' THEN 1 ELSE 0 END) AS pending
FROM v_command
GROUP BY site, machine, shift_date, shift_name;
