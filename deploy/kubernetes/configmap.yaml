# semmapd's config file in the cluster: the options that differ from their defaults
# (deploy/semmapd.toml lists every option; add any of its lines here).
apiVersion: v1
kind: ConfigMap
metadata:
  name: semmapd-config
  labels:
    app.kubernetes.io/name: semmapd
data:
  semmapd.toml: |
    # All interfaces of the pod, on the port the Service and the probes name.
    listen = "0.0.0.0:50051"
    # Every MapService call needs a token (the Secret semmapd-tokens, deploy/README.md); the
    # health service answers without one, as the kubelet's probes need.
    auth-tokens = "/etc/semmap/tokens/tokens"
    # The kubelet's grpc probes speak plaintext only, so the port has no TLS of its own: run it
    # behind a TLS-terminating mesh or ingress, or give tls-cert/tls-key and switch the probes to
    # `semmap health --tls-ca ...` exec probes (deploy/README.md).
    insecure = true
    workers = 2
    shutdown-grace-s = 5
