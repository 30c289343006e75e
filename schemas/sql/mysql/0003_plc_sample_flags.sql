-- PlcSample v2: per-variable status and reconnect gaps are reported in flags (issue 12).
ALTER TABLE plc_sample ADD COLUMN flags_json VARCHAR(1024) NOT NULL DEFAULT '[]';
