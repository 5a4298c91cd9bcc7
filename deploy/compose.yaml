# The whole system on one host, every service its own container, over mutual TLS and
# access control exactly as across sites. Before the first `docker compose up`:
#   deploy/tls/make-certs.sh deploy/tls/out            # CA and certificates
#   dacm acl --router-site a --out deploy/tls/out/acl.json5
#   echo "DACM_SECURITY__COMMAND_SECRET=$(openssl rand -hex 32)" > deploy/secrets.env
# The compose router is site a; its certificate must name "router" (the service's
# host name here): add it with `dacm certs --out deploy/tls/out --router a=router,127.0.0.1`.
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

services:
  router:
    <<: *dacm
    depends_on: []
    command: ["router"]
    environment:
      DACM_ROUTER__LISTEN: '["tls/0.0.0.0:7447"]'
      DACM_ROUTER__ACCESS_CONTROL: /etc/dacm/tls/acl.json5
      DACM_ROUTER__LEASE_MS: "1000"
      DACM_ROUTER__TLS__CA: /etc/dacm/tls/ca.pem
      DACM_ROUTER__TLS__CERT: /etc/dacm/tls/router-a.pem
      DACM_ROUTER__TLS__KEY: /etc/dacm/tls/router-a.key
    ports: ["7447:7447"]

  ingest:
    <<: *dacm
    command: ["ingest", "--udp-host", "0.0.0.0", "--metrics-port", "9101"]
    environment:
      <<: *client-env
      DACM_ZENOH__TLS__CERT: /etc/dacm/tls/ingest.pem
      DACM_ZENOH__TLS__KEY: /etc/dacm/tls/ingest.key
      DACM_INGEST__STATIONS: '[{"id": "local", "source": ""}]'
    ports: ["30010:30010/udp"]

  tracker-1: &tracker
    <<: *dacm
    command: ["tracker", "--metrics-port", "9102"]
    environment:
      <<: *client-env
      DACM_ZENOH__TLS__CERT: /etc/dacm/tls/tracker.pem
      DACM_ZENOH__TLS__KEY: /etc/dacm/tls/tracker.key

  tracker-2: *tracker

  deconflict-1: &deconflict
    <<: *dacm
    command: ["deconflict", "--metrics-port", "9104"]
    environment:
      <<: *client-env
      DACM_ZENOH__TLS__CERT: /etc/dacm/tls/deconflict.pem
      DACM_ZENOH__TLS__KEY: /etc/dacm/tls/deconflict.key

  deconflict-2: *deconflict

  api:
    <<: *dacm
    command: ["api", "--host", "0.0.0.0", "--port", "8080", "--db", "/var/lib/dacm/dacm.sqlite3"]
    environment:
      <<: *client-env
      DACM_ZENOH__TLS__CERT: /etc/dacm/tls/api.pem
      DACM_ZENOH__TLS__KEY: /etc/dacm/tls/api.key
    volumes: ["./tls/out:/etc/dacm/tls:ro", "api-data:/var/lib/dacm"]
    ports: ["8080:8080"]

volumes:
  api-data: {}
