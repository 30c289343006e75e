-- roadtwin twin-store schema, version 0001 (MariaDB >= 10.6 / MySQL 8 dialect).
-- The SQLite twin of this file is ../sqlite/0001_init.sql: same tables, same columns, same keys;
-- tests/test_twin_store_schema.py fails when they drift.
--
-- Conventions
--   t_ns    BIGINT, ns since the Unix epoch (UTC), the time of the measurement at its source.
--   t_utc   DATETIME(6), the same instant in UTC, written by the store (for Grafana $__timeFilter).
--   *_json  JSON text of a list/dict field of the message.
--   Primary keys are the natural identity of a message, so a replayed message is a duplicate
--   that the store's upsert ignores (idempotent writes).
--   Time-series tables are RANGE-partitioned on t_ns by UTC day. The migration creates only the
--   catch-all partition `pmax`; the store (MySQLBackend.ensure_day_partitions) splits pmax into
--   day partitions ahead of time and drops day partitions older than the retention. MariaDB
--   requires the partition column in every unique key: t_ns is in each primary key.
-- Statements are separated by a semicolon at the end of a line (the migration runner's rule).

CREATE TABLE IF NOT EXISTS tag_fix (
  site         VARCHAR(64)  NOT NULL,
  tag          VARCHAR(64)  NOT NULL,
  t_ns         BIGINT       NOT NULL,
  t_utc        DATETIME(6)  NOT NULL,
  seq          BIGINT       NOT NULL,
  x_m          DOUBLE       NOT NULL,
  y_m          DOUBLE       NOT NULL,
  z_m          DOUBLE       NOT NULL,
  cov_xx_m2    DOUBLE       NULL,
  cov_xy_m2    DOUBLE       NULL,
  cov_xz_m2    DOUBLE       NULL,
  cov_yy_m2    DOUBLE       NULL,
  cov_yz_m2    DOUBLE       NULL,
  cov_zz_m2    DOUBLE       NULL,
  solver       VARCHAR(32)  NOT NULL,
  filter_name  VARCHAR(32)  NOT NULL,
  n_anchors    INT          NOT NULL,
  residual_m   DOUBLE       NULL,
  flags_json   VARCHAR(1024) NOT NULL,
  PRIMARY KEY (site, tag, t_ns),
  KEY ix_tag_fix_time (site, t_utc)
) ENGINE=InnoDB DEFAULT CHARSET=utf8mb4
  PARTITION BY RANGE (t_ns) (PARTITION pmax VALUES LESS THAN MAXVALUE);

CREATE TABLE IF NOT EXISTS machine_pose (
  site         VARCHAR(64)  NOT NULL,
  machine      VARCHAR(64)  NOT NULL,
  t_ns         BIGINT       NOT NULL,
  t_utc        DATETIME(6)  NOT NULL,
  x_m          DOUBLE       NOT NULL,
  y_m          DOUBLE       NOT NULL,
  z_m          DOUBLE       NOT NULL,
  heading_deg  DOUBLE       NOT NULL,
  pitch_deg    DOUBLE       NOT NULL,
  roll_deg     DOUBLE       NOT NULL,
  fit_rms_m    DOUBLE       NULL,
  tags_json    VARCHAR(1024) NOT NULL,
  quality      VARCHAR(16)  NOT NULL,
  flags_json   VARCHAR(1024) NOT NULL,
  PRIMARY KEY (site, machine, t_ns),
  KEY ix_machine_pose_time (site, machine, t_utc)
) ENGINE=InnoDB DEFAULT CHARSET=utf8mb4
  PARTITION BY RANGE (t_ns) (PARTITION pmax VALUES LESS THAN MAXVALUE);

CREATE TABLE IF NOT EXISTS plc_sample (
  site         VARCHAR(64)  NOT NULL,
  machine      VARCHAR(64)  NOT NULL,
  t_ns         BIGINT       NOT NULL,
  t_utc        DATETIME(6)  NOT NULL,
  values_json  TEXT         NOT NULL,
  quality      VARCHAR(32)  NOT NULL,
  PRIMARY KEY (site, machine, t_ns),
  KEY ix_plc_sample_time (site, machine, t_utc)
) ENGINE=InnoDB DEFAULT CHARSET=utf8mb4
  PARTITION BY RANGE (t_ns) (PARTITION pmax VALUES LESS THAN MAXVALUE);

-- The command audit is kept forever (not partitioned, no retention).
CREATE TABLE IF NOT EXISTS machine_command (
  command_id   VARCHAR(64)  NOT NULL,
  site         VARCHAR(64)  NOT NULL,
  machine      VARCHAR(64)  NOT NULL,
  t_ns         BIGINT       NOT NULL,
  t_utc        DATETIME(6)  NOT NULL,
  operator     VARCHAR(64)  NOT NULL,
  target       VARCHAR(128) NOT NULL,
  value_json   VARCHAR(1024) NOT NULL,
  reason       VARCHAR(1024) NOT NULL,
  PRIMARY KEY (command_id),
  KEY ix_machine_command_time (site, machine, t_ns)
) ENGINE=InnoDB DEFAULT CHARSET=utf8mb4;

CREATE TABLE IF NOT EXISTS command_result (
  command_id   VARCHAR(64)  NOT NULL,
  t_ns         BIGINT       NOT NULL,
  site         VARCHAR(64)  NOT NULL,
  machine      VARCHAR(64)  NOT NULL,
  t_utc        DATETIME(6)  NOT NULL,
  status       VARCHAR(16)  NOT NULL,
  message      VARCHAR(1024) NOT NULL,
  PRIMARY KEY (command_id, t_ns),
  KEY ix_command_result_time (site, machine, t_ns)
) ENGINE=InnoDB DEFAULT CHARSET=utf8mb4;

-- Latest Health per (site, service, instance): an upsert that only moves forward in t_ns.
CREATE TABLE IF NOT EXISTS health (
  site          VARCHAR(64)  NOT NULL,
  service       VARCHAR(64)  NOT NULL,
  instance      VARCHAR(64)  NOT NULL,
  t_ns          BIGINT       NOT NULL,
  t_utc         DATETIME(6)  NOT NULL,
  status        VARCHAR(32)  NOT NULL,
  uptime_s      DOUBLE       NOT NULL,
  counters_json TEXT         NOT NULL,
  PRIMARY KEY (site, service, instance)
) ENGINE=InnoDB DEFAULT CHARSET=utf8mb4;
