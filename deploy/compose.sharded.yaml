# The sharded layout on one host: `docker compose -f compose.yaml -f compose.sharded.yaml up`.
# Regions are hashed over two tracker shards and two deconflict shards (--shard k/2), each shard
# an active and a hot standby (services/common/shards.py, services/deconflict/shards.py), and a
# second ingest: point every station at both (dual-homed: the same report through both is merged
# once, services/ingest/). A drone is commanded by the deconflict shard of the region its twin
# is in and handed over with its state, under a higher epoch, when it crosses a border; a shard
# hears its neighbours' twins within their reach (deconflict.halo_m at most).
x-dacm: &dacm
  image: dacm:latest
  build: {context: .., dockerfile: deploy/Dockerfile}
  restart: unless-stopped
  env_file: [secrets.env]
  volumes: ["./tls/out:/etc/dacm/tls:ro"]
  depends_on: [router]

x-client-env: &client-env
  DACM_ZENOH__CONNECT: '["tls/router:7447"]'
  DACM_ZENOH__LEASE_MS: "1000"
  DACM_ZENOH__TLS__CA: /etc/dacm/tls/ca.pem

x-tracker-env: &tracker-env
  <<: *client-env
  DACM_ZENOH__TLS__CERT: /etc/dacm/tls/tracker.pem
  DACM_ZENOH__TLS__KEY: /etc/dacm/tls/tracker.key

x-deconflict-env: &deconflict-env
  <<: *client-env
  DACM_ZENOH__TLS__CERT: /etc/dacm/tls/deconflict.pem
  DACM_ZENOH__TLS__KEY: /etc/dacm/tls/deconflict.key

services:
  ingest-2:
    <<: *dacm
    command: ["ingest", "--udp-host", "0.0.0.0", "--metrics-port", "9111"]
    environment:
      <<: *client-env
      DACM_ZENOH__TLS__CERT: /etc/dacm/tls/ingest.pem
      DACM_ZENOH__TLS__KEY: /etc/dacm/tls/ingest.key
      DACM_INGEST__STATIONS: '[{"id": "local", "source": ""}]'
    ports: ["30011:30010/udp"]

  tracker-1:
    <<: *dacm
    command: ["tracker", "--shard", "0/2", "--metrics-port", "9102"]
    environment: *tracker-env
  tracker-2:
    <<: *dacm
    command: ["tracker", "--shard", "0/2", "--metrics-port", "9102"]
    environment: *tracker-env
  tracker-3:
    <<: *dacm
    command: ["tracker", "--shard", "1/2", "--metrics-port", "9102"]
    environment: *tracker-env
  tracker-4:
    <<: *dacm
    command: ["tracker", "--shard", "1/2", "--metrics-port", "9102"]
    environment: *tracker-env

  deconflict-1:
    <<: *dacm
    command: ["deconflict", "--shard", "0/2", "--metrics-port", "9104"]
    environment: *deconflict-env
  deconflict-2:
    <<: *dacm
    command: ["deconflict", "--shard", "0/2", "--metrics-port", "9104"]
    environment: *deconflict-env
  deconflict-3:
    <<: *dacm
    command: ["deconflict", "--shard", "1/2", "--metrics-port", "9104"]
    environment: *deconflict-env
  deconflict-4:
    <<: *dacm
    command: ["deconflict", "--shard", "1/2", "--metrics-port", "9104"]
    environment: *deconflict-env
