# The gRPC port of semmapd inside the cluster (the StatefulSet's serviceName): one semmapd owns
# one store, so the name has one endpoint, the pod semmapd-0.
apiVersion: v1
kind: Service
metadata:
  name: semmapd
  labels:
    app.kubernetes.io/name: semmapd
spec:
  selector:
    app.kubernetes.io/name: semmapd
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
