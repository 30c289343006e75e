# Grafana data source provisioning: the roadtwin twin store (MariaDB/MySQL), read-only account
# roadtwin_grafana (deploy/mysql/init.sql). Copy to /etc/grafana/provisioning/datasources/.
# The session time zone must be UTC: t_utc / the views' `time` columns are UTC, and Grafana's
# $__timeFilter expands to FROM_UNIXTIME(...), which MySQL evaluates in the session zone.
apiVersion: 1
datasources:
  - name: roadtwin MySQL
    uid: roadtwin-mysql
    type: mysql
    access: proxy
    url: db.mine.local:3306
    user: roadtwin_grafana
    jsonData:
      database: roadtwin
      timezone: "+00:00"
      maxOpenConns: 10
      maxIdleConns: 2
      connMaxLifetime: 14400
    secureJsonData:
      password: $ROADTWIN_GRAFANA_DB_PASSWORD
