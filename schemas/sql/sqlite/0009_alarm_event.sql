-- Alarm events of the twin view (issue 21, ISA-18.2 in spirit): every raise, clear,
-- acknowledge, shelve and unshelve of an alarm, with its priority, cause and, for the
-- operator's actions, who and why (the audit). Written by the dashboard service
-- (roadtwin.dashboard.alarms); counted by Grafana and `roadtwin stats` through v_alarm.

CREATE TABLE IF NOT EXISTS alarm_event (
  site         TEXT    NOT NULL,
  machine      TEXT    NOT NULL,
  alarm        TEXT    NOT NULL,
  t_ns         INTEGER NOT NULL,
  event        TEXT    NOT NULL,
  t_utc        TEXT    NOT NULL,
  priority     TEXT    NOT NULL,
  message      TEXT    NOT NULL,
  operator     TEXT    NOT NULL DEFAULT '',
  reason       TEXT    NOT NULL DEFAULT '',
  PRIMARY KEY (site, machine, alarm, t_ns, event)
);

CREATE INDEX IF NOT EXISTS ix_alarm_event_time ON alarm_event (site, t_ns);

DROP VIEW IF EXISTS v_alarm;

CREATE VIEW v_alarm AS
SELECT site, machine, alarm, t_utc AS time, t_ns, event, priority, message, operator, reason
FROM alarm_event;
