#!/usr/bin/env bash
# The api tests run against PostgreSQL too: start the local server if it is not running.
set -u
URL_HOST=127.0.0.1
URL_PORT=5432
if command -v pg_isready >/dev/null && pg_isready -q -h "$URL_HOST" -p "$URL_PORT"; then
    exit 0
fi
echo "PostgreSQL is not answering on $URL_HOST:$URL_PORT; starting it" >&2
if command -v pg_ctlcluster >/dev/null; then
    for cluster in $(pg_lsclusters -h 2>/dev/null | awk '{print $1"/"$2}'); do
        pg_ctlcluster "${cluster%/*}" "${cluster#*/}" start || true
    done
fi
command -v service >/dev/null && service postgresql start >/dev/null 2>&1 || true
for _ in $(seq 1 30); do
    pg_isready -q -h "$URL_HOST" -p "$URL_PORT" && exit 0
    sleep 1
done
echo "PostgreSQL did not come up on $URL_HOST:$URL_PORT; the postgres api tests will fail" >&2
exit 0
