#!/usr/bin/env bash
# Make the fabric's CA and every certificate of the three-site example (deploy/sites/).
#
#   deploy/tls/make-certs.sh OUT_DIR [DRONE ...]
#
# The CA is made in OUT_DIR when it has none (keep ca.key off the hosts: copy each
# host only ca.pem and its own certificates). Router certificates are valid for the
# addresses of deploy/sites/*.toml; edit ROUTERS for yours. Each drone's link agent
# gets a certificate named link-DRONE, the role its router's access control knows.
set -euo pipefail
out=${1:?usage: make-certs.sh OUT_DIR [DRONE ...]}
shift
dacm=${DACM:-dacm}
ROUTERS=(
  "a=router-a.example.net,10.10.0.1,127.0.0.1"
  "b=router-b.example.net,10.20.0.1,127.0.0.1"
  "c=router-c.example.net,10.30.0.1,127.0.0.1"
)
args=()
for r in "${ROUTERS[@]}"; do args+=(--router "$r"); done
for role in ingest tracker deconflict api monitor; do args+=(--service "$role"); done
for drone in "$@"; do args+=(--service "link-$drone"); done
"$dacm" certs --out "$out" "${args[@]}"
chmod 600 "$out"/*.key
echo "certificates in $out; now: dacm acl --router-site a --router-site b --router-site c" \
     "$(printf -- '--drone %s ' "$@")--out $out/acl.json5" >&2
