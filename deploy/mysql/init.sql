-- roadtwin production database and per-service accounts (run once as a MariaDB admin):
--   mysql -uroot < deploy/mysql/init.sql
-- Accounts are created LOCKED with a placeholder password; set real secrets and unlock them
-- (see README.md). Re-running is harmless (IF NOT EXISTS everywhere, GRANTs are idempotent).
-- Replace '%' by the subnet of the service hosts where you can (e.g. '10.1.2.%').
-- The services read each password from /etc/roadtwin/secrets/<account>.password
-- ([store] password_file / admin_password_file of deploy/site.example.toml, host rt-db.mine.local).
-- Over the network require TLS: ALTER USER '<account>'@'%' REQUIRE SSL; the store's URL then
-- carries ?ssl_ca=/etc/roadtwin/tls/mysql-ca.pem (deploy/mysql/README.md).

CREATE DATABASE IF NOT EXISTS roadtwin CHARACTER SET utf8mb4 COLLATE utf8mb4_unicode_ci;

-- Migrator: applies schemas/sql/mysql/*.sql and maintains day partitions (twin-store admin_url).
CREATE USER IF NOT EXISTS 'roadtwin_migrator'@'%' IDENTIFIED BY '__SET_ME__' ACCOUNT LOCK;
-- CREATE VIEW, SHOW VIEW: the views for people of migration 0002. DELETE: the hourly retention
-- of health_history ([store] health_history_days; time series go by dropped day partitions).
GRANT SELECT, INSERT, UPDATE, DELETE, CREATE, ALTER, DROP, INDEX, REFERENCES, CREATE VIEW, SHOW VIEW
  ON roadtwin.* TO 'roadtwin_migrator'@'%';

-- twin-store writer: rows only (no DDL, no DELETE: a writer bug cannot drop history).
CREATE USER IF NOT EXISTS 'roadtwin_store'@'%' IDENTIFIED BY '__SET_ME__' ACCOUNT LOCK;
GRANT SELECT, INSERT, UPDATE ON roadtwin.* TO 'roadtwin_store'@'%';

-- Dashboard, Grafana, stats: read only.
CREATE USER IF NOT EXISTS 'roadtwin_reader'@'%' IDENTIFIED BY '__SET_ME__' ACCOUNT LOCK;
GRANT SELECT ON roadtwin.* TO 'roadtwin_reader'@'%';

-- Grafana (dashboards/grafana): read only; at most 10 connections and 30 s per statement
-- (MariaDB MAX_STATEMENT_TIME; on MySQL 8 drop that clause and set max_execution_time).
CREATE USER IF NOT EXISTS 'roadtwin_grafana'@'%' IDENTIFIED BY '__SET_ME__' ACCOUNT LOCK;
ALTER USER 'roadtwin_grafana'@'%' WITH MAX_USER_CONNECTIONS 10 MAX_STATEMENT_TIME 30;
GRANT SELECT ON roadtwin.* TO 'roadtwin_grafana'@'%';

-- plc-collector has no database account: its command audit (MachineCommand, CommandResult)
-- reaches MySQL through the bus and twin-store.
