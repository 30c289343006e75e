-- roadtwin twin-store schema, version 0002 (MariaDB >= 10.6 / MySQL 8): tables and views for
-- people (dashboard authors, Grafana, the stats jobs). SQLite twin: ../sqlite/0002_people.sql,
-- same tables, views and columns. docs/stats.md describes every view.
--
-- 1. The time-series tables are re-partitioned by UTC day on t_utc (RANGE COLUMNS), so the
--    filter people write, `WHERE $__timeFilter(time)` / `t_utc BETWEEN ...`, prunes to the days
--    asked for (before: partitions on t_ns, and a t_utc filter read every partition). MariaDB
--    wants the partition column in every unique key, so t_utc ends each primary key (it is a
--    function of t_ns: the key identifies the same rows). A filter on t_ns alone still uses
--    the primary key in every partition (an index range per day).
-- 2. health_history keeps every Health (health keeps the latest only); plc_tag is the catalogue
--    of PLC variable names with their unit (the store adds names it sees); site_info,
--    site_anchor, machine_tag hold the site file's geometry (written by the store at start),
--    shift_calendar the shifts of the [shifts] calendar, expanded to UTC instants.
-- 3. Views (v_*): row-by-row views over one table (v_pose, v_tag_fix, v_plc_value,
--    v_health_history) are merged into the query by the optimiser, so a time filter on their
--    `time` column prunes partitions. Views with window functions (v_pose_speed, v_pose_gap)
--    or aggregates (v_command_shift, v_freshness_*) are computed before an outer filter applies:
--    fine for small tables, for a month of poses filter inside your own query (docs/stats.md).
-- Statements are separated by a semicolon at the end of a line (the migration runner's rule);
-- each is re-runnable (IF NOT EXISTS / OR REPLACE / a re-partition that is a no-op the 2nd time).

ALTER TABLE tag_fix DROP PRIMARY KEY, ADD PRIMARY KEY (site, tag, t_ns, t_utc)
  PARTITION BY RANGE COLUMNS (t_utc) (PARTITION pmax VALUES LESS THAN (MAXVALUE));

ALTER TABLE machine_pose DROP PRIMARY KEY, ADD PRIMARY KEY (site, machine, t_ns, t_utc)
  PARTITION BY RANGE COLUMNS (t_utc) (PARTITION pmax VALUES LESS THAN (MAXVALUE));

ALTER TABLE plc_sample DROP PRIMARY KEY, ADD PRIMARY KEY (site, machine, t_ns, t_utc)
  PARTITION BY RANGE COLUMNS (t_utc) (PARTITION pmax VALUES LESS THAN (MAXVALUE));

-- Latest fix per tag (v_freshness_tag) by a loose index scan.
CREATE INDEX IF NOT EXISTS ix_tag_fix_tag_time ON tag_fix (site, tag, t_utc);

CREATE TABLE IF NOT EXISTS health_history (
  site          VARCHAR(64)  NOT NULL,
  service       VARCHAR(64)  NOT NULL,
  instance      VARCHAR(64)  NOT NULL,
  t_ns          BIGINT       NOT NULL,
  t_utc         DATETIME(6)  NOT NULL,
  status        VARCHAR(32)  NOT NULL,
  uptime_s      DOUBLE       NOT NULL,
  counters_json TEXT         NOT NULL,
  PRIMARY KEY (site, service, instance, t_ns),
  KEY ix_health_history_time (site, t_utc)
) ENGINE=InnoDB DEFAULT CHARSET=utf8mb4;

CREATE TABLE IF NOT EXISTS plc_tag (
  site         VARCHAR(64)  NOT NULL,
  machine      VARCHAR(64)  NOT NULL,
  name         VARCHAR(128) NOT NULL,
  unit         VARCHAR(16)  NOT NULL,
  first_t_ns   BIGINT       NOT NULL,
  PRIMARY KEY (site, machine, name)
) ENGINE=InnoDB DEFAULT CHARSET=utf8mb4;

CREATE TABLE IF NOT EXISTS site_info (
  site              VARCHAR(64)   NOT NULL,
  frame             VARCHAR(64)   NOT NULL,
  description       VARCHAR(1024) NOT NULL,
  axis_x0_m         DOUBLE        NOT NULL,
  axis_y0_m         DOUBLE        NOT NULL,
  axis_z0_m         DOUBLE        NOT NULL,
  axis_ux           DOUBLE        NOT NULL,
  axis_uy           DOUBLE        NOT NULL,
  axis_grade        DOUBLE        NOT NULL,
  axis_heading_deg  DOUBLE        NOT NULL,
  axis_source       VARCHAR(32)   NOT NULL,
  pose_gap_s        DOUBLE        NOT NULL,
  timezone          VARCHAR(64)   NOT NULL,
  written_t_ns      BIGINT        NOT NULL,
  PRIMARY KEY (site)
) ENGINE=InnoDB DEFAULT CHARSET=utf8mb4;

CREATE TABLE IF NOT EXISTS site_anchor (
  site         VARCHAR(64)  NOT NULL,
  anchor       VARCHAR(64)  NOT NULL,
  x_m          DOUBLE       NOT NULL,
  y_m          DOUBLE       NOT NULL,
  z_m          DOUBLE       NOT NULL,
  in_site_file INT          NOT NULL,
  written_t_ns BIGINT       NOT NULL,
  PRIMARY KEY (site, anchor)
) ENGINE=InnoDB DEFAULT CHARSET=utf8mb4;

CREATE TABLE IF NOT EXISTS machine_tag (
  site         VARCHAR(64)  NOT NULL,
  machine      VARCHAR(64)  NOT NULL,
  tag          VARCHAR(64)  NOT NULL,
  body_x_m     DOUBLE       NOT NULL,
  body_y_m     DOUBLE       NOT NULL,
  body_z_m     DOUBLE       NOT NULL,
  in_site_file INT          NOT NULL,
  written_t_ns BIGINT       NOT NULL,
  PRIMARY KEY (site, machine, tag)
) ENGINE=InnoDB DEFAULT CHARSET=utf8mb4;

-- One row per shift instance: [start_utc, end_utc) in UTC, its local date and name.
CREATE TABLE IF NOT EXISTS shift_calendar (
  site           VARCHAR(64)  NOT NULL,
  start_utc      DATETIME(6)  NOT NULL,
  end_utc        DATETIME(6)  NOT NULL,
  start_ns       BIGINT       NOT NULL,
  end_ns         BIGINT       NOT NULL,
  shift_date     VARCHAR(10)  NOT NULL,
  shift_name     VARCHAR(32)  NOT NULL,
  utc_offset_min INT          NOT NULL,
  PRIMARY KEY (site, start_utc),
  KEY ix_shift_calendar_end (site, end_utc)
) ENGINE=InnoDB DEFAULT CHARSET=utf8mb4;

-- Pose for people: UTC time, a good-pose flag, position along / across the planned axis.
--   along_axis_m   s = (p - a) . u           (u: plan-view unit vector of the axis)
--   lateral_dev_m  d = (y - a_y) u_x - (x - a_x) u_y      (+ = left of the axis)
--   vertical_dev_m z - (a_z + s * grade)
--   heading_dev_deg heading - axis heading, wrapped to [-180, 180]
CREATE OR REPLACE VIEW v_pose AS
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

-- Speed between consecutive poses of a machine (window: see the header note on filtering).
CREATE OR REPLACE VIEW v_pose_speed AS
SELECT site, machine, time, t_ns, x_m, y_m, along_axis_m,
       (t_ns - LAG(t_ns) OVER w) / 1e9 AS dt_s,
       SQRT(POW(x_m - LAG(x_m) OVER w, 2) + POW(y_m - LAG(y_m) OVER w, 2)
            + POW(z_m - LAG(z_m) OVER w, 2)) / ((t_ns - LAG(t_ns) OVER w) / 1e9) AS speed_mps,
       (along_axis_m - LAG(along_axis_m) OVER w) / ((t_ns - LAG(t_ns) OVER w) / 1e9) AS advance_mps
FROM v_pose
WINDOW w AS (PARTITION BY site, machine ORDER BY t_ns);

-- Intervals without a pose longer than site_info.pose_gap_s ([shifts] pose_gap_s).
CREATE OR REPLACE VIEW v_pose_gap AS
SELECT g.site, g.machine, g.gap_start, g.gap_end, g.gap_s
FROM (SELECT site, machine, LAG(t_utc) OVER w AS gap_start, t_utc AS gap_end,
             (t_ns - LAG(t_ns) OVER w) / 1e9 AS gap_s
      FROM machine_pose WINDOW w AS (PARTITION BY site, machine ORDER BY t_ns)) g
JOIN site_info s ON s.site = g.site
WHERE g.gap_s > s.pose_gap_s;

-- Tag fixes with a one-number position spread and an NLOS flag.
CREATE OR REPLACE VIEW v_tag_fix AS
SELECT f.site, f.tag, f.t_utc AS time, f.t_ns, f.x_m, f.y_m, f.z_m, f.n_anchors, f.residual_m,
       SQRT(f.cov_xx_m2 + f.cov_yy_m2 + f.cov_zz_m2) AS sigma_m, f.solver, f.filter_name,
       f.flags_json,
       CASE WHEN f.flags_json LIKE '%nlos%' THEN 1 ELSE 0 END AS nlos
FROM tag_fix f;

-- PLC values by name, typed: num_value (numbers; booleans as 1/0), bool_value (1/0 for
-- booleans, else NULL), text_value (strings), unit from plc_tag.
CREATE OR REPLACE VIEW v_plc_value AS
SELECT s.site, s.machine, s.t_utc AS time, s.t_ns, t.name, t.unit,
       CASE JSON_TYPE(JSON_EXTRACT(s.values_json, CONCAT('$."', t.name, '"')))
         WHEN 'INTEGER' THEN CAST(JSON_VALUE(s.values_json, CONCAT('$."', t.name, '"')) AS DOUBLE)
         WHEN 'DOUBLE' THEN CAST(JSON_VALUE(s.values_json, CONCAT('$."', t.name, '"')) AS DOUBLE)
         WHEN 'BOOLEAN' THEN CASE WHEN JSON_EXTRACT(s.values_json, CONCAT('$."', t.name, '"')) = 'true' THEN 1.0 ELSE 0.0 END
         ELSE NULL END AS num_value,
       CASE JSON_TYPE(JSON_EXTRACT(s.values_json, CONCAT('$."', t.name, '"')))
         WHEN 'BOOLEAN' THEN CASE WHEN JSON_EXTRACT(s.values_json, CONCAT('$."', t.name, '"')) = 'true' THEN 1 ELSE 0 END
         ELSE NULL END AS bool_value,
       CASE JSON_TYPE(JSON_EXTRACT(s.values_json, CONCAT('$."', t.name, '"')))
         WHEN 'STRING' THEN JSON_VALUE(s.values_json, CONCAT('$."', t.name, '"'))
         ELSE NULL END AS text_value,
       s.quality
FROM plc_sample s
JOIN plc_tag t ON t.site = s.site AND t.machine = s.machine
WHERE JSON_EXTRACT(s.values_json, CONCAT('$."', t.name, '"')) IS NOT NULL;

CREATE OR REPLACE VIEW v_health_history AS
SELECT site, service, instance, t_utc AS time, t_ns, status, uptime_s, counters_json,
       CASE WHEN status IN ('ok', 'degraded') THEN 1 ELSE 0 END AS up
FROM health_history;

-- Freshness: age of the latest Health per service instance, of the latest fix per tag and
-- of the latest pose per machine, against this server's UTC clock.
CREATE OR REPLACE VIEW v_freshness_service AS
SELECT site, service, instance, t_utc AS last_seen, status, uptime_s,
       TIMESTAMPDIFF(MICROSECOND, t_utc, UTC_TIMESTAMP(6)) / 1e6 AS age_s
FROM health;

CREATE OR REPLACE VIEW v_freshness_tag AS
SELECT l.site, l.tag, mt.machine, l.last_seen,
       TIMESTAMPDIFF(MICROSECOND, l.last_seen, UTC_TIMESTAMP(6)) / 1e6 AS age_s
FROM (SELECT site, tag, MAX(t_utc) AS last_seen FROM tag_fix GROUP BY site, tag) l
LEFT JOIN machine_tag mt ON mt.site = l.site AND mt.tag = l.tag;

CREATE OR REPLACE VIEW v_freshness_machine AS
SELECT site, machine, MAX(t_utc) AS last_seen,
       TIMESTAMPDIFF(MICROSECOND, MAX(t_utc), UTC_TIMESTAMP(6)) / 1e6 AS age_s
FROM machine_pose GROUP BY site, machine;

CREATE OR REPLACE VIEW v_shift AS
SELECT site, shift_date, shift_name, start_utc, end_utc, start_ns, end_ns, utc_offset_min,
       CONCAT(shift_date, ' ', shift_name) AS shift_label
FROM shift_calendar;

-- Commands with their latest outcome ('pending' while none) and the shift they fell in.
CREATE OR REPLACE VIEW v_command AS
SELECT c.command_id, c.site, c.machine, c.t_utc AS time, c.t_ns, c.operator, c.target,
       c.value_json, c.reason,
       COALESCE(r.status, 'pending') AS outcome, r.t_utc AS outcome_time, r.message AS outcome_message,
       (r.t_ns - c.t_ns) / 1e9 AS latency_s,
       sc.shift_date, sc.shift_name
FROM machine_command c
LEFT JOIN command_result r ON r.command_id = c.command_id
  AND r.t_ns = (SELECT MAX(r2.t_ns) FROM command_result r2 WHERE r2.command_id = c.command_id)
LEFT JOIN shift_calendar sc ON sc.site = c.site AND sc.start_ns <= c.t_ns AND c.t_ns < sc.end_ns;

CREATE OR REPLACE VIEW v_command_shift AS
SELECT site, machine, shift_date, shift_name, COUNT(*) AS commands,
       SUM(CASE WHEN outcome = 'executed' THEN 1 ELSE 0 END) AS executed,
       SUM(CASE WHEN outcome = 'rejected' THEN 1 ELSE 0 END) AS rejected,
       SUM(CASE WHEN outcome = 'failed' THEN 1 ELSE 0 END) AS failed,
       SUM(CASE WHEN outcome = 'pending' THEN 1 ELSE 0 END) AS pending
FROM v_command
GROUP BY site, machine, shift_date, shift_name;
