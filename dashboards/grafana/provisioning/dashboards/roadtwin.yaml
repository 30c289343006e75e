# Grafana dashboard provisioning: load the JSON of dashboards/grafana/dashboards/.
# Copy to /etc/grafana/provisioning/dashboards/ and the JSON files to the path below.
apiVersion: 1
providers:
  - name: roadtwin
    folder: roadtwin
    type: file
    disableDeletion: true
    allowUiUpdates: false
    options:
      path: /var/lib/grafana/dashboards/roadtwin
