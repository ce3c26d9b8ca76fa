#!/usr/bin/env bash
# Entry point of the urbanmodel image; the cluster test runs this same script.
#   scheduler [dask scheduler options]     a Dask scheduler (default port 8786)
#   worker ADDRESS [dask worker options]   a Dask worker process with the package
#   run|demo|info ...                      the urbanmodel command line
#   anything else                          executed as given
set -euo pipefail
cmd="${1:-}"
[ $# -gt 0 ] && shift
case "$cmd" in
    scheduler)
        exec dask scheduler --dashboard-address "${URBANMODEL_DASHBOARD:-:8787}" "$@"
        ;;
    worker)
        [ $# -ge 1 ] || { echo "usage: worker tcp://SCHEDULER:8786 [options]" >&2; exit 2; }
        addr="$1"
        shift
        exec dask worker "$addr" \
            --nworkers "${URBANMODEL_NWORKERS:-1}" \
            --nthreads "${URBANMODEL_NTHREADS:-1}" \
            --dashboard-address "${URBANMODEL_DASHBOARD:-:0}" "$@"
        ;;
    run|demo|info)
        exec urbanmodel "$cmd" "$@"
        ;;
    "")
        exec urbanmodel --help
        ;;
    *)
        exec "$cmd" "$@"
        ;;
esac
