#!/usr/bin/env bash
# Run a command under mpirun, keeping standard output of rank 0 only
# (standard error of every rank stays visible).
if [ "${OMPI_COMM_WORLD_RANK:-${PMI_RANK:-0}}" != "0" ]; then
  exec "$@" > /dev/null
fi
exec "$@"
