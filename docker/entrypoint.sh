#!/bin/sh
# The image's two roles (docs/deployment.md):
#   replica [ARGS]   flexinv serve on $FLEXINV_BIND (0.0.0.0): Zenoh $FLEXINV_ZENOH_PORT, HTTP $FLEXINV_HTTP_PORT
#   router  [ARGS]   flexinv router on $FLEXINV_BIND:$FLEXINV_ZENOH_PORT
#   anything else    the flexinv command of that name (flexinv submit ..., flexinv batch ...)
# ARGS are added to the command line (--zenoh-config FILE, --zenoh-connect EP, ...).
set -eu
role="${1:-replica}"
[ $# -gt 0 ] && shift
# the HEALTHCHECK reads the role from here (it runs beside this process, not under it)
echo "$role" > /tmp/flexinv-role
case "$role" in
  router)
    exec flexinv router --listen "tcp/${FLEXINV_BIND}:${FLEXINV_ZENOH_PORT}" --zenoh-insecure "$@" ;;
  replica)
    exec flexinv serve --zenoh-listen "tcp/${FLEXINV_BIND}:${FLEXINV_ZENOH_PORT}" --zenoh-insecure \
      --http "${FLEXINV_BIND}:${FLEXINV_HTTP_PORT}" --store "${FLEXINV_STORE}" "$@" ;;
  *)
    exec flexinv "$role" "$@" ;;
esac
