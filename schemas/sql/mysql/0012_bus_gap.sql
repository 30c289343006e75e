-- Spans lost on the bus (issue 22): a recovering subscriber (twin-store) that notices missed
-- samples asks the publisher's cache for them; what the cache no longer holds is lost, and
-- twin-store records it here: when it noticed, which key (the one last received from that
-- publisher; the subscription's wildcard if none yet), how many samples. The archiver writes
-- the same record into its file (MCAP metadata "roadtwin.bus_gap"). SQLite twin:
-- ../sqlite/0012_bus_gap.sql.

CREATE TABLE IF NOT EXISTS bus_gap (
  site         VARCHAR(64)   NOT NULL,
  service      VARCHAR(64)   NOT NULL,
  instance     VARCHAR(64)   NOT NULL,
  key_expr     VARCHAR(255)  NOT NULL,
  t_ns         BIGINT        NOT NULL,
  t_utc        DATETIME(6)   NOT NULL,
  samples      BIGINT        NOT NULL,
  PRIMARY KEY (site, service, instance, key_expr, t_ns),
  KEY ix_bus_gap_time (site, t_ns)
) ENGINE=InnoDB DEFAULT CHARSET=utf8mb4;

CREATE OR REPLACE VIEW v_bus_gap AS
SELECT site, service, instance, key_expr, t_utc AS time, t_ns, samples
FROM bus_gap;
