-- Spans lost on the bus (issue 22): a recovering subscriber (twin-store) that notices missed
-- samples asks the publisher's cache for them; what the cache no longer holds is lost, and
-- twin-store records it here: when it noticed, which key (the one last received from that
-- publisher; the subscription's wildcard if none yet), how many samples. The archiver writes
-- the same record into its file (MCAP metadata "roadtwin.bus_gap"). MySQL twin:
-- ../mysql/0012_bus_gap.sql.

CREATE TABLE IF NOT EXISTS bus_gap (
  site         TEXT    NOT NULL,
  service      TEXT    NOT NULL,
  instance     TEXT    NOT NULL,
  key_expr     TEXT    NOT NULL,
  t_ns         INTEGER NOT NULL,
  t_utc        TEXT    NOT NULL,
  samples      INTEGER NOT NULL,
  PRIMARY KEY (site, service, instance, key_expr, t_ns)
);

CREATE INDEX IF NOT EXISTS ix_bus_gap_time ON bus_gap (site, t_ns);

DROP VIEW IF EXISTS v_bus_gap;

CREATE VIEW v_bus_gap AS
SELECT site, service, instance, key_expr, t_utc AS time, t_ns, samples
FROM bus_gap;
