-- Alarm events of the twin view (issue 21, ISA-18.2 in spirit): every raise, clear,
-- acknowledge, shelve and unshelve of an alarm, with its priority, cause and, for the
-- operator's actions, who and why (the audit). Written by the dashboard service
-- (roadtwin.dashboard.alarms); counted by Grafana and `roadtwin stats` through v_alarm.

CREATE TABLE IF NOT EXISTS alarm_event (
  site         VARCHAR(64)   NOT NULL,
  machine      VARCHAR(64)   NOT NULL,
  alarm        VARCHAR(32)   NOT NULL,
  t_ns         BIGINT        NOT NULL,
  event        VARCHAR(16)   NOT NULL,
  t_utc        DATETIME(6)   NOT NULL,
  priority     VARCHAR(16)   NOT NULL,
  message      VARCHAR(1024) NOT NULL,
  operator     VARCHAR(64)   NOT NULL DEFAULT '',
  reason       VARCHAR(1024) NOT NULL DEFAULT '',
  PRIMARY KEY (site, machine, alarm, t_ns, event),
  KEY ix_alarm_event_time (site, t_ns)
) ENGINE=InnoDB DEFAULT CHARSET=utf8mb4;

CREATE OR REPLACE VIEW v_alarm AS
SELECT site, machine, alarm, t_utc AS time, t_ns, event, priority, message, operator, reason
FROM alarm_event;
