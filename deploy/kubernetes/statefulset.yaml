# One semmapd with its RocksDB store on a persistent volume (one pod: the store is opened by one
# server at a time, and a second replica would be a second, separate map store).
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: semmapd
  labels:
    app.kubernetes.io/name: semmapd
spec:
  serviceName: semmapd
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: semmapd
  template:
    metadata:
      labels:
        app.kubernetes.io/name: semmapd
    spec:
      # SIGTERM: in-flight calls get shutdown-grace-s, then every map is checkpointed.
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: semmapd
          image: semmap:latest
          imagePullPolicy: IfNotPresent
          # The image's entrypoint is semmapd; these replace its default flags.
          command: ["/usr/bin/semmapd"]
          args: ["--config", "/etc/semmap/semmapd.toml", "--data-dir", "/var/lib/semmap"]
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
          # Kubernetes' own gRPC probe (grpc.health.v1): SERVING once the store is open and the
          # port bound; NOT_SERVING from SIGTERM on and while the store refuses writes.
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 20
            timeoutSeconds: 5
            failureThreshold: 3
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              memory: 8Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /var/lib/semmap
            - name: config
              mountPath: /etc/semmap/semmapd.toml
              subPath: semmapd.toml
              readOnly: true
            - name: tokens
              mountPath: /etc/semmap/tokens
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: semmapd-config
        - name: tokens
          secret:
            secretName: semmapd-tokens
            defaultMode: 0440
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 50Gi
