#!/usr/bin/env bash
# Entry point of the urbanmodel image; the cluster tests run this same script.
#   scheduler [dask scheduler options]     a Dask scheduler (default port 8786)
#   worker ADDRESS [dask worker options]   a Dask worker process with the package
#   run|demo|info|config|train|calibrate   the urbanmodel command line
#   anything else                          executed as given
#
# TLS: with URBANMODEL_TLS_CA_FILE, URBANMODEL_TLS_CERT and URBANMODEL_TLS_KEY set
# (all three: PEM files from scripts/make_certs.sh), the scheduler and the workers
# get --tls-ca-file/--tls-cert/--tls-key, so they accept only peers with a
# certificate signed by the CA, and the scheduler listens on tls:// (--protocol
# tls). The urbanmodel commands take TLS from [graph] tls_ca_file, tls_cert and
# tls_key of their --config file (docker/cluster.toml in the compose file).
#   URBANMODEL_DASHBOARD   dashboard address (scheduler default :8787, workers :0)
#   URBANMODEL_NWORKERS, URBANMODEL_NTHREADS   worker processes and threads (1, 1)
set -euo pipefail
cmd="${1:-}"
[ $# -gt 0 ] && shift

tls=()
tls_env="${URBANMODEL_TLS_CA_FILE:-}${URBANMODEL_TLS_CERT:-}${URBANMODEL_TLS_KEY:-}"
if [ -n "$tls_env" ] && { [ "$cmd" = scheduler ] || [ "$cmd" = worker ]; }; then
    for var in URBANMODEL_TLS_CA_FILE URBANMODEL_TLS_CERT URBANMODEL_TLS_KEY; do
        val="${!var:-}"
        if [ -z "$val" ]; then
            echo "entrypoint: $var is not set: set all three of URBANMODEL_TLS_CA_FILE," \
                "URBANMODEL_TLS_CERT, URBANMODEL_TLS_KEY or none" >&2
            exit 2
        fi
        if [ ! -r "$val" ]; then
            echo "entrypoint: $var=$val is not a readable file (make the certificates" \
                "with scripts/make_certs.sh; the containers run as uid $(id -u))" >&2
            exit 2
        fi
    done
    tls=(--tls-ca-file "$URBANMODEL_TLS_CA_FILE" --tls-cert "$URBANMODEL_TLS_CERT"
        --tls-key "$URBANMODEL_TLS_KEY")
fi

case "$cmd" in
    scheduler)
        [ ${#tls[@]} -eq 0 ] || tls+=(--protocol tls)
        exec dask scheduler --dashboard-address "${URBANMODEL_DASHBOARD:-:8787}" \
            ${tls[@]+"${tls[@]}"} "$@"
        ;;
    worker)
        [ $# -ge 1 ] || { echo "usage: worker tcp://SCHEDULER:8786 [options]" >&2; exit 2; }
        addr="$1"
        shift
        if [ ${#tls[@]} -gt 0 ] && [ "${addr#tls://}" = "$addr" ]; then
            echo "entrypoint: worker $addr: with URBANMODEL_TLS_* set the scheduler" \
                "address must be tls://HOST:PORT" >&2
            exit 2
        fi
        exec dask worker "$addr" \
            --nworkers "${URBANMODEL_NWORKERS:-1}" \
            --nthreads "${URBANMODEL_NTHREADS:-1}" \
            --dashboard-address "${URBANMODEL_DASHBOARD:-:0}" \
            ${tls[@]+"${tls[@]}"} "$@"
        ;;
    run|demo|info|config|train|calibrate)
        exec urbanmodel "$cmd" "$@"
        ;;
    "")
        exec urbanmodel --help
        ;;
    *)
        exec "$cmd" "$@"
        ;;
esac
