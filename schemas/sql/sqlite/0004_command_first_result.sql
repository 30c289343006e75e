-- v_command shows the FIRST result of a command id, not the latest (issue 12): plc-collector
-- decides a command id once; a replay of it gets a second result, "rejected" (check replayed),
-- which must not hide what the command did. v_command_shift reads v_command by name.

DROP VIEW IF EXISTS v_command;

CREATE VIEW v_command AS
SELECT c.command_id, c.site, c.machine, c.t_utc AS time, c.t_ns, c.operator, c.target,
       c.value_json, c.reason,
       COALESCE(r.status, 'pending') AS outcome, r.t_utc AS outcome_time, r.message AS outcome_message,
       (r.t_ns - c.t_ns) / 1e9 AS latency_s,
       sc.shift_date, sc.shift_name
FROM machine_command c
LEFT JOIN command_result r ON r.command_id = c.command_id
  AND r.t_ns = (SELECT MIN(r2.t_ns) FROM command_result r2 WHERE r2.command_id = c.command_id)
LEFT JOIN shift_calendar sc ON sc.site = c.site AND sc.start_ns <= c.t_ns AND c.t_ns < sc.end_ns;
