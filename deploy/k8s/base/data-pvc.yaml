# The data directory every engine node shares (scene bundle files, whose records live in
# Redis, and the folders uploads are staged in: one file system, since a scene is swapped in
# by renames). Needs a storage class that offers ReadWriteMany (NFS, CephFS, a cloud file
# share): set storageClassName for your cluster.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: andon-data
  labels:
    app.kubernetes.io/name: andon
    app.kubernetes.io/component: data
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 20Gi
