# One site's configuration. The certificates and secrets are not here: create them with
#   kubectl -n dacm create secret generic dacm-tls --from-file=deploy/tls/out/
#   kubectl -n dacm create secret generic dacm-secrets \
#     --from-literal=DACM_SECURITY__COMMAND_SECRET=$(openssl rand -hex 32)
apiVersion: v1
kind: ConfigMap
metadata:
  name: dacm-config
  namespace: dacm
data:
  site.toml: |
    [zenoh]
    connect = ["tls/dacm-router.dacm.svc.cluster.local:7447"]
    lease_ms = 1000
    [zenoh.tls]
    ca = "/etc/dacm/tls/ca.pem"
    [router]
    listen = ["tls/0.0.0.0:7447"]
    access_control = "/etc/dacm/tls/acl.json5"
    lease_ms = 1000
    [router.tls]
    ca = "/etc/dacm/tls/ca.pem"
    cert = "/etc/dacm/tls/router-a.pem"
    key = "/etc/dacm/tls/router-a.key"
    [ingest]
    udp_host = "0.0.0.0"
    [api]
    host = "0.0.0.0"
    db_path = "/var/lib/dacm/dacm.sqlite3"
