# Grafana loads every dashboard JSON in /etc/grafana/dashboards (deploy/grafana/dashboards).
apiVersion: 1
providers:
  - name: cfnet
    folder: CFNet
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /etc/grafana/dashboards
      foldersFromFilesStructure: false
