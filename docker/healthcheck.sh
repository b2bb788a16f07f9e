#!/bin/sh
# HEALTHCHECK of the freespace image: GET /healthz on the address `freespace serve` listens on,
# FREESPACE_ADDR (default 127.0.0.1:8080, as the server's); a wildcard address (0.0.0.0, [::])
# is probed on loopback. Set the address with FREESPACE_ADDR, not --addr, so the probe follows.
addr="${FREESPACE_ADDR:-127.0.0.1:8080}"
port="${addr##*:}"
host="${addr%:*}"
case "$host" in
"" | 0.0.0.0) host=127.0.0.1 ;;
"[::]") host="[::1]" ;;
esac
exec curl -fsS --max-time 4 -o /dev/null "http://$host:$port/healthz"
