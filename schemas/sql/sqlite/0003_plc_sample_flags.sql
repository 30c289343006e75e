-- PlcSample v2: per-variable status and reconnect gaps are reported in flags (issue 12).
ALTER TABLE plc_sample ADD COLUMN flags_json TEXT NOT NULL DEFAULT '[]';
