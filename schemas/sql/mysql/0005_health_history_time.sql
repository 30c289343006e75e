-- health_history is kept for [store] health_history_days (default 30): the twin-store's hourly
-- maintenance deletes older rows by t_ns, which this index serves (the primary key starts with
-- site, service, instance; ix_health_history_time with site).

CREATE INDEX IF NOT EXISTS ix_health_history_t_ns ON health_history (t_ns);
