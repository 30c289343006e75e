-- Issue 22: machine_command keeps every command seen on the bus, a flood of forged ones
-- included; each row now says whether it authenticated and, where the store knows it
-- already, its outcome. authenticated: 1 the signature verifies with an operator's key
-- (twin-store reads [plc.commands] operators_file), 0 unsigned or not verifying, NULL not
-- known (no keys at the store). outcome: 'rejected' for a command that did not authenticate
-- (plc-collector refuses every one), else NULL (the collector's CommandResult says).
-- command_result keeps the check that refused a command.
ALTER TABLE machine_command ADD COLUMN authenticated INTEGER;
ALTER TABLE machine_command ADD COLUMN outcome TEXT;
ALTER TABLE command_result ADD COLUMN check_name TEXT NOT NULL DEFAULT '';

-- v_command: the first result's outcome, else what the store knows, else 'pending';
-- authenticated as above (a result that names an authentication check says 0).
DROP VIEW IF EXISTS v_command_shift;

DROP VIEW IF EXISTS v_command;

CREATE VIEW v_command AS
SELECT c.command_id, c.site, c.machine, c.t_utc AS time, c.t_ns, c.operator, c.target,
       c.value_json, c.reason,
       COALESCE(r.status, c.outcome, 'pending') AS outcome, r.t_utc AS outcome_time,
       r.message AS outcome_message,
       (r.t_ns - c.t_ns) / 1e9 AS latency_s,
       sc.shift_date, sc.shift_name,
       COALESCE(c.authenticated,
                CASE WHEN r.check_name IN ('wrong_site', 'unknown_machine', 'unsigned',
                                           'unknown_operator', 'unknown_key', 'bad_signature')
                     THEN 0 WHEN r.status IS NOT NULL THEN 1 END) AS authenticated
FROM machine_command c
LEFT JOIN command_result r ON r.command_id = c.command_id
  AND r.t_ns = (SELECT MIN(r2.t_ns) FROM command_result r2 WHERE r2.command_id = c.command_id)
LEFT JOIN shift_calendar sc ON sc.site = c.site AND sc.start_ns <= c.t_ns AND c.t_ns < sc.end_ns;

-- Per shift: the authenticated commands and their outcomes; the others counted apart.
CREATE VIEW v_command_shift AS
SELECT site, machine, shift_date, shift_name,
       SUM(CASE WHEN authenticated = 0 THEN 0 ELSE 1 END) AS commands,
       SUM(CASE WHEN outcome = 'executed' AND COALESCE(authenticated, 1) <> 0 THEN 1 ELSE 0 END) AS executed,
       SUM(CASE WHEN outcome = 'rejected' AND COALESCE(authenticated, 1) <> 0 THEN 1 ELSE 0 END) AS rejected,
       SUM(CASE WHEN outcome = 'failed' THEN 1 ELSE 0 END) AS failed,
       SUM(CASE WHEN outcome = 'pending' AND COALESCE(authenticated, 1) <> 0 THEN 1 ELSE 0 END) AS pending,
       SUM(CASE WHEN authenticated = 0 THEN 1 ELSE 0 END) AS unauthenticated
FROM v_command
GROUP BY site, machine, shift_date, shift_name;
