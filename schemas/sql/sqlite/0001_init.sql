-- roadtwin twin-store schema, version 0001, SQLite dialect (the embedded default store).
-- Same logical schema as ../mysql/0001_init.sql (tests/test_twin_store_schema.py checks it).
-- Differences: SQLite types (INTEGER/REAL/TEXT; t_utc is ISO-8601 TEXT 'YYYY-MM-DD HH:MM:SS.ffffff',
-- which sorts like the DATETIME(6) of MySQL), no partitions (retention is a DELETE by t_ns,
-- SQLiteBackend.delete_before), indexes declared as separate statements, STRICT tables.
-- Statements are separated by a semicolon at the end of a line (the migration runner's rule).

CREATE TABLE IF NOT EXISTS tag_fix (
  site         TEXT    NOT NULL,
  tag          TEXT    NOT NULL,
  t_ns         INTEGER NOT NULL,
  t_utc        TEXT    NOT NULL,
  seq          INTEGER NOT NULL,
  x_m          REAL    NOT NULL,
  y_m          REAL    NOT NULL,
  z_m          REAL    NOT NULL,
  cov_xx_m2    REAL    NULL,
  cov_xy_m2    REAL    NULL,
  cov_xz_m2    REAL    NULL,
  cov_yy_m2    REAL    NULL,
  cov_yz_m2    REAL    NULL,
  cov_zz_m2    REAL    NULL,
  solver       TEXT    NOT NULL,
  filter_name  TEXT    NOT NULL,
  n_anchors    INTEGER NOT NULL,
  residual_m   REAL    NULL,
  flags_json   TEXT    NOT NULL,
  PRIMARY KEY (site, tag, t_ns)
) STRICT;
CREATE INDEX IF NOT EXISTS ix_tag_fix_time ON tag_fix (site, t_utc);

CREATE TABLE IF NOT EXISTS machine_pose (
  site         TEXT    NOT NULL,
  machine      TEXT    NOT NULL,
  t_ns         INTEGER NOT NULL,
  t_utc        TEXT    NOT NULL,
  x_m          REAL    NOT NULL,
  y_m          REAL    NOT NULL,
  z_m          REAL    NOT NULL,
  heading_deg  REAL    NOT NULL,
  pitch_deg    REAL    NOT NULL,
  roll_deg     REAL    NOT NULL,
  fit_rms_m    REAL    NULL,
  tags_json    TEXT    NOT NULL,
  quality      TEXT    NOT NULL,
  flags_json   TEXT    NOT NULL,
  PRIMARY KEY (site, machine, t_ns)
) STRICT;
CREATE INDEX IF NOT EXISTS ix_machine_pose_time ON machine_pose (site, machine, t_utc);

CREATE TABLE IF NOT EXISTS plc_sample (
  site         TEXT    NOT NULL,
  machine      TEXT    NOT NULL,
  t_ns         INTEGER NOT NULL,
  t_utc        TEXT    NOT NULL,
  values_json  TEXT    NOT NULL,
  quality      TEXT    NOT NULL,
  PRIMARY KEY (site, machine, t_ns)
) STRICT;
CREATE INDEX IF NOT EXISTS ix_plc_sample_time ON plc_sample (site, machine, t_utc);

CREATE TABLE IF NOT EXISTS machine_command (
  command_id   TEXT    NOT NULL,
  site         TEXT    NOT NULL,
  machine      TEXT    NOT NULL,
  t_ns         INTEGER NOT NULL,
  t_utc        TEXT    NOT NULL,
  operator     TEXT    NOT NULL,
  target       TEXT    NOT NULL,
  value_json   TEXT    NOT NULL,
  reason       TEXT    NOT NULL,
  PRIMARY KEY (command_id)
) STRICT;
CREATE INDEX IF NOT EXISTS ix_machine_command_time ON machine_command (site, machine, t_ns);

CREATE TABLE IF NOT EXISTS command_result (
  command_id   TEXT    NOT NULL,
  t_ns         INTEGER NOT NULL,
  site         TEXT    NOT NULL,
  machine      TEXT    NOT NULL,
  t_utc        TEXT    NOT NULL,
  status       TEXT    NOT NULL,
  message      TEXT    NOT NULL,
  PRIMARY KEY (command_id, t_ns)
) STRICT;
CREATE INDEX IF NOT EXISTS ix_command_result_time ON command_result (site, machine, t_ns);

CREATE TABLE IF NOT EXISTS health (
  site          TEXT    NOT NULL,
  service       TEXT    NOT NULL,
  instance      TEXT    NOT NULL,
  t_ns          INTEGER NOT NULL,
  t_utc         TEXT    NOT NULL,
  status        TEXT    NOT NULL,
  uptime_s      REAL    NOT NULL,
  counters_json TEXT    NOT NULL,
  PRIMARY KEY (site, service, instance)
) STRICT;
