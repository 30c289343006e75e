-- CI / test accounts (idempotent). Run as root by .ci/run; tests/test_twin_store_mysql.py
-- also runs it. Same privilege split as init.sql, with known test passwords, on `roadtwin`
-- and on the per-test databases `roadtwin_test_<random>` (database-name pattern grant).
-- Never use these passwords outside CI.

CREATE DATABASE IF NOT EXISTS roadtwin CHARACTER SET utf8mb4 COLLATE utf8mb4_unicode_ci;

CREATE USER IF NOT EXISTS 'roadtwin_migrator'@'127.0.0.1' IDENTIFIED BY 'ci-migrator';
CREATE USER IF NOT EXISTS 'roadtwin_migrator'@'localhost' IDENTIFIED BY 'ci-migrator';
GRANT SELECT, INSERT, UPDATE, DELETE, CREATE, ALTER, DROP, INDEX, REFERENCES, CREATE VIEW, SHOW VIEW
  ON roadtwin.* TO 'roadtwin_migrator'@'127.0.0.1', 'roadtwin_migrator'@'localhost';
GRANT SELECT, INSERT, UPDATE, DELETE, CREATE, ALTER, DROP, INDEX, REFERENCES, CREATE VIEW, SHOW VIEW
  ON `roadtwin\_test\_%`.* TO 'roadtwin_migrator'@'127.0.0.1', 'roadtwin_migrator'@'localhost';

CREATE USER IF NOT EXISTS 'roadtwin_store'@'127.0.0.1' IDENTIFIED BY 'ci-store';
CREATE USER IF NOT EXISTS 'roadtwin_store'@'localhost' IDENTIFIED BY 'ci-store';
GRANT SELECT, INSERT, UPDATE ON roadtwin.* TO 'roadtwin_store'@'127.0.0.1', 'roadtwin_store'@'localhost';
GRANT SELECT, INSERT, UPDATE
  ON `roadtwin\_test\_%`.* TO 'roadtwin_store'@'127.0.0.1', 'roadtwin_store'@'localhost';

CREATE USER IF NOT EXISTS 'roadtwin_reader'@'127.0.0.1' IDENTIFIED BY 'ci-reader';
CREATE USER IF NOT EXISTS 'roadtwin_reader'@'localhost' IDENTIFIED BY 'ci-reader';
GRANT SELECT ON roadtwin.* TO 'roadtwin_reader'@'127.0.0.1', 'roadtwin_reader'@'localhost';
GRANT SELECT ON `roadtwin\_test\_%`.* TO 'roadtwin_reader'@'127.0.0.1', 'roadtwin_reader'@'localhost';

-- Grafana: read only, with a per-statement time limit (MariaDB) so a heavy dashboard cannot
-- hold the server; see deploy/mysql/README.md.
CREATE USER IF NOT EXISTS 'roadtwin_grafana'@'127.0.0.1' IDENTIFIED BY 'ci-grafana';
CREATE USER IF NOT EXISTS 'roadtwin_grafana'@'localhost' IDENTIFIED BY 'ci-grafana';
ALTER USER 'roadtwin_grafana'@'127.0.0.1', 'roadtwin_grafana'@'localhost'
  WITH MAX_USER_CONNECTIONS 10 MAX_STATEMENT_TIME 30;
GRANT SELECT ON roadtwin.* TO 'roadtwin_grafana'@'127.0.0.1', 'roadtwin_grafana'@'localhost';
GRANT SELECT ON `roadtwin\_test\_%`.* TO 'roadtwin_grafana'@'127.0.0.1', 'roadtwin_grafana'@'localhost';
